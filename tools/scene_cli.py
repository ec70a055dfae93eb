"""``hemosuction scene``: list, show, validate and author scenes (USD, schema v1; cm, Y up inside).

    hemosuction scene list                      the built-in scenes
    hemosuction scene show NAME|PATH            what a scene holds, after conversion to cm / Y up
    hemosuction scene validate PATH             exit 0 and "OK …", or exit 2 and the problem on stderr
    hemosuction scene author NAME --out PATH    a built-in's shipped stage, in any units (written atomically)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .cli_types import number


def register(subparsers) -> None:
    """Add the ``scene`` subcommand and its actions."""
    parser = subparsers.add_parser(
        "scene",
        help="list, show, validate and author USD scenes",
        description=(
            "Scenes are USD stages (schema v1, see hemosuction.scenes.usd). Any metersPerUnit and up axis (Y or Z) "
            "is accepted; everything shown is converted to centimetres with y up."
        ),
    )
    actions = parser.add_subparsers(dest="scene_action", metavar="ACTION")
    parser.set_defaults(func=lambda args: _help(parser))

    listing = actions.add_parser("list", help="list the built-in scenes")
    listing.set_defaults(func=_list)

    show = actions.add_parser("show", help="summarise a scene (built-in name or USD path), in cm, y up")
    show.add_argument("scene", metavar="NAME|PATH", help="a built-in name (see 'scene list') or a USD file")
    add_composition_flag(show)
    show.set_defaults(func=_show)

    validate = actions.add_parser("validate", help="check a USD file against the scene schema (exit 0 OK, 2 bad)")
    validate.add_argument("path", metavar="PATH", help="a USD file (.usda, .usdc, .usd), or a built-in name")
    add_composition_flag(validate)
    validate.set_defaults(func=_validate)

    author = actions.add_parser(
        "author", help="write a built-in scene's stage (its shipped data, solid included), to start a scene of one's own",
        description="Write a built-in's shipped stage in the given units and up axis. It carries the tissue and "
                    "obstacle meshes and their union (role \"solid\"), the walls the fluid meets: after editing "
                    "the meshes, delete /Cavity/Solid so that the loader unites them again.")
    author.add_argument("name", metavar="NAME", help="a built-in name (see 'scene list')")
    author.add_argument("--out", required=True, metavar="PATH", help="output file; its suffix picks the format")
    author.add_argument(
        "--meters-per-unit",
        type=number(0.0, 1e6, strict_minimum=True),
        default=0.01,
        help="stage units to write in [m per unit], in (0, 1e6] (default 0.01: cm)",
    )
    author.add_argument("--up-axis", choices=("Y", "Z"), default="Y", help="stage up axis to write (default Y)")
    author.set_defaults(func=_author)


def add_composition_flag(parser: argparse.ArgumentParser) -> None:
    """``--allow-composition-errors``: load a stage that USD could not compose as written (refused by default)."""
    parser.add_argument("--allow-composition-errors", action="store_true",
                        help="load a stage that USD could not compose as written (a missing sublayer, a reference "
                             "cycle, an asset that is not a layer) as USD composed it, listing the problems as "
                             "warnings; by default such a stage is refused (exit 2)")


def _help(parser: argparse.ArgumentParser) -> int:
    parser.print_help()
    return 2


def _list(args) -> int:
    from hemosuction.scenes import builtin_names, builtin_path
    from hemosuction.scenes.author import builtin_description_text

    for name in builtin_names():
        print(f"{name:8s} {builtin_description_text(name)}")
        print(f"{'':8s} {builtin_path(name)}")
    return 0


def _vec(v) -> str:
    return "(" + ", ".join(f"{float(c):.4g}" for c in v) + ")"


def summary(scene) -> str:
    """A human-readable summary of a scene, in cm, y up."""
    e, s, m = scene.emitter, scene.suction, scene.landmarks
    low, high = scene.tissue_vertices.min(axis=0), scene.tissue_vertices.max(axis=0)
    lines = [
        f"scene     {scene.name}" + (f"  ({scene.source})" if scene.source else "  (built in code)"),
        f"source    metersPerUnit {scene.source_meters_per_unit:g}, up axis {scene.source_up_axis}"
        "  (shown in cm, y up)",
        f"solid     {len(scene.tissue_vertices)} vertices, {len(scene.tissue_triangles)} triangles, "
        f"bounds {_vec(low)} – {_vec(high)} cm, hash {scene.solid_hash}",
    ]
    for k, (a, b) in enumerate(scene.obstacle_boxes, start=1):
        lines.append(f"obstacle  {k}: {_vec(a)} – {_vec(b)} cm")
    lines += [
        f"domain    {_vec(scene.domain_min)} – {_vec(scene.domain_max)} cm",
        f"tool box  {_vec(scene.tool_min)} – {_vec(scene.tool_max)} cm (nozzle tip)",
        f"emitter   at {_vec(e.position)} cm, direction {_vec(e.direction)}, speed {e.speed:g} cm/s, "
        f"rate {e.rate:g} particles/step, max {e.max_particles} particles, width {e.width:g} cm "
        f"({e.count_across} across)",
        f"suction   start {_vec(s.start)} cm, K {s.strength:g} cm³/step, sigma {_vec(s.sigma)} cm, "
        f"y_goal {s.y_goal:g} cm, height {s.height:g} cm",
        "landmarks flow ends " + (", ".join(_vec(p) for p in m.flow_ends) or "none"),
        "          flow middle " + (_vec(m.flow_middle) if m.flow_middle is not None else "none"),
        "          fixed emission " + (_vec(m.fixed_emission) if m.fixed_emission is not None else "none"),
    ]
    if m.end_to_emit_paths:
        for path in m.end_to_emit_paths:
            lines.append("          end-to-emit " + " → ".join(_vec(p) for p in path))
    else:
        lines.append("          end-to-emit none (straight from each end to the emitter)")
    if scene.layers:
        home = Path(scene.layers[0]).resolve().parent
        outside = [layer for layer in scene.layers[1:] if not _inside(layer, home)]
        lines.append(f"layers    {len(scene.layers)} composed: " + ", ".join(Path(p).name for p in scene.layers))
        lines.append("          from outside the stage's folder: " + (", ".join(outside) or "none"))
    for warning in scene.warnings:
        lines.append(f"warning   {warning}")
    return "\n".join(lines)


def _inside(path: str, folder: Path) -> bool:
    try:
        Path(path).resolve().relative_to(folder)
    except ValueError:
        return False
    return True


def _show(args) -> int:
    from hemosuction.scenes import SceneError, resolve

    try:
        scene = resolve(args.scene, allow_composition_errors=args.allow_composition_errors)
    except SceneError as exc:
        print(exc, file=sys.stderr)
        return 2
    print(summary(scene))
    return 0


def _validate(args) -> int:
    from hemosuction.scenes import SceneError, resolve

    try:
        scene = resolve(args.path, allow_composition_errors=args.allow_composition_errors)
    except SceneError as exc:
        print(exc, file=sys.stderr)
        return 2
    print(
        f"OK {args.path}: scene '{scene.name}', schema v1, {len(scene.tissue_triangles)} triangles "
        f"(solid {scene.solid_hash}), "
        f"{len(scene.obstacle_boxes)} obstacle(s), {len(scene.landmarks.flow_ends)} flow end(s)"
        + (f", {len(scene.warnings)} warning(s):" if scene.warnings else "")
    )
    for warning in scene.warnings:
        print(f"  warning: {warning}")
    return 0


def _author(args) -> int:
    from hemosuction.scenes import author_builtin, builtin_names

    from .outputs import OutputError, OutputPaths

    if args.name not in builtin_names():
        print(f"no built-in scene {args.name!r}; built-ins: {', '.join(builtin_names())}", file=sys.stderr)
        return 2
    with OutputPaths() as outputs:
        try:
            outputs.file("--out", args.out)
            path = author_builtin(args.name, args.out, meters_per_unit=args.meters_per_unit, up_axis=args.up_axis)
        except OutputError as exc:
            print(f"hemosuction scene author: {exc}", file=sys.stderr)
            return 2
        except (OSError, ValueError) as exc:
            print(f"hemosuction scene author: --out {args.out}: {exc}", file=sys.stderr)
            return 2
    print(f"wrote {path} (built-in '{args.name}', metersPerUnit {args.meters_per_unit:g}, up axis {args.up_axis})")
    return 0
