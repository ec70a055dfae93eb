"""``hemosuction scene``: list, show, validate and author scenes (USD, schema v1; cm, Y up inside).

    hemosuction scene list                      the built-in scenes
    hemosuction scene show NAME|PATH            what a scene holds, after conversion to cm / Y up
    hemosuction scene validate PATH             exit 0 and "OK …", or exit 2 and the problem on stderr
    hemosuction scene author NAME --out PATH    a built-in's shipped stage, in any units (written atomically)
    hemosuction scene generate --kind KIND --seed N --out PATH [--meters-per-unit M] [--up-axis Y|Z]
    hemosuction scene generate --suite NAME --out DIR
                                                procedural cavities (scenes.procedural), written atomically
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
    _register_generate(actions)


_GENERATE_EPILOG = """\
kinds (lengths in cm; every cavity 2-6 deep, at most 17 x 17, turned by a drawn multiple of 90 degrees):
  trough   a rounded rectangle 9-14 x 5-8 whose floor slopes 1-5 %, a tissue ridge 0.4-0.9 high across it
           (wall to wall, or leaving a gap at one side); the bleed upstream of the ridge
  bowl     an elliptical basin (semi-axes 3-6.5) with a rounded floor, up to two pockets and up to two pillars
           (obstacles the nozzle keeps out of); the bleed anywhere on its wall
  channel  a channel 2.2-3 wide with closed ends, L-, U- or T-shaped (by seed % 3: 0 L, 1 U, 2 T), sloping away
           from the bleed at one end
  pools    two or three round pools joined by shallow passes; the bleed on the first pool's wall

Every cavity is drawn from numpy's default_rng by kind and seed (the same ones give the same file, byte for byte);
its bleed sits on a wall at a drawn height, direction and speed (3.5-8 cm/s, 1-2 particles/step); it passes 'scene
validate', fills during the warm-up (the cavity holds all the bleed ever emits), its tool box spans the whole pool,
and it carries the landmarks of every baseline (flowEnd, flowMiddle, fixedEmission, endToEmitPath) and its walls as
a "solid" mesh. --suite standard writes 24 fixed cavities, trough-01 ... pools-06 (each kind with seeds 1-6, written
in cm, m and mm, Y and Z up), one DIR/NAME.usda each.
"""


def _register_generate(actions) -> None:
    from hemosuction.scenes.procedural import KINDS, MAX_SEED, SUITES

    from .cli_types import integer

    generate = actions.add_parser(
        "generate", help="write procedural cavities: one (--kind, --seed) or a named suite (--suite)",
        description="Write a procedural cavity (troughs, bowls, channels, pools; see below) drawn from a seed, or "
                    "every cavity of a named suite, as schema-v1 stages (written atomically).",
        epilog=_GENERATE_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    which = generate.add_mutually_exclusive_group(required=True)
    which.add_argument("--kind", choices=KINDS, help="the kind of cavity to draw (with --seed)")
    which.add_argument("--suite", choices=tuple(SUITES), help="write every cavity of this suite into --out (a folder)")
    generate.add_argument("--seed", type=integer(0, MAX_SEED), metavar="N",
                          help=f"seed of the draw, an integer in [0, {MAX_SEED}] (with --kind)")
    generate.add_argument("--out", required=True, metavar="PATH",
                          help="with --kind: the file to write (.usda, .usdc or .usd); with --suite: the folder")
    generate.add_argument("--meters-per-unit", type=number(0.0, 1e6, strict_minimum=True), metavar="M",
                          help="stage units to write in [m per unit], in (0, 1e6] (default 0.01: cm; with --kind)")
    generate.add_argument("--up-axis", choices=("Y", "Z"),
                          help="stage up axis to write (default Y; with --kind)")
    generate.set_defaults(func=_generate)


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
    return "(" + ", ".join(f"{float(c) + 0.0:.4g}" for c in v) + ")"  # + 0.0: no "-0"


def summary(scene) -> str:
    """A human-readable summary of a scene, in cm, y up."""
    from hemosuction.scenes import scene_camera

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
    whose = "the stage's" if scene.camera is not None else "default (straight down)"
    try:
        camera = scene_camera(scene)
    except ValueError as exc:  # a domain too wide for the default camera's image: said, not a traceback
        lines.append(f"camera    {whose}: none can be made ({exc})")
    else:
        lines.append(f"camera    {whose}: at {_vec(camera.center)} cm looking along {_vec(camera.pose[:3, 2])}, "
                     f"{camera.width} x {camera.height} pixels, fx {camera.fx:.4g} fy {camera.fy:.4g}")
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
        f"{len(scene.obstacle_boxes)} obstacle(s), {len(scene.landmarks.flow_ends)} flow end(s), "
        + (f"its own camera ({scene.camera.width} x {scene.camera.height} pixels)" if scene.camera is not None
           else "the default camera")
        + (f", {len(scene.warnings)} warning(s):" if scene.warnings else "")
    )
    for warning in scene.warnings:
        print(f"  warning: {warning}")
    return 0


def _author(args) -> int:
    from hemosuction.scenes import author_builtin, builtin_names

    from .experiment_cli import outside_others
    from .outputs import OutputError, OutputPaths

    if args.name not in builtin_names():
        print(f"no built-in scene {args.name!r}; built-ins: {', '.join(builtin_names())}", file=sys.stderr)
        return 2
    with OutputPaths() as outputs:
        try:
            outputs.usd_file("--out", args.out, replaces=("scene",))
            outside_others("--out", args.out)
            path = author_builtin(args.name, args.out, meters_per_unit=args.meters_per_unit, up_axis=args.up_axis)
        except OutputError as exc:
            print(f"hemosuction scene author: {exc}", file=sys.stderr)
            return 2
        except (OSError, ValueError) as exc:
            print(f"hemosuction scene author: --out {args.out}: {exc}", file=sys.stderr)
            return 2
    print(f"wrote {path} (built-in '{args.name}', metersPerUnit {args.meters_per_unit:g}, up axis {args.up_axis})")
    return 0


def _generate(args) -> int:
    """``scene generate``: the flags checked, every output path checked (and its folders made) before any drawing,
    then each stage drawn and written atomically (``scenes.procedural.write_cavity``)."""
    from hemosuction.scenes import procedural

    from .experiment_cli import outside_others
    from .outputs import OutputError, OutputPaths

    def fail(message: str) -> int:
        print(f"hemosuction scene generate: {message}", file=sys.stderr)
        return 2

    if args.kind is not None and args.seed is None:
        return fail("--seed: required with --kind (the seed of the draw)")
    if args.suite is not None:
        given = [flag for flag, value in (("--seed", args.seed), ("--meters-per-unit", args.meters_per_unit),
                                          ("--up-axis", args.up_axis)) if value is not None]
        if given:
            return fail(f"{given[0]}: not with --suite (each of its cavities has its own seed, units and up axis)")
    meters_per_unit = 0.01 if args.meters_per_unit is None else args.meters_per_unit
    up_axis = args.up_axis or "Y"
    with OutputPaths() as outputs:
        try:
            if args.suite is None:
                outputs.usd_file("--out", args.out, replaces=("scene",))
                outside_others("--out", args.out)
            else:
                specs = procedural.suite_stages(args.suite)
                folder = outputs.folder("--out", args.out)
                outside_others("--out", folder / specs[0].name)  # the folder itself or one it lies in
                for spec in specs:
                    outputs.usd_file("--out", folder / f"{spec.name}.usda", replaces=("scene",))
                names = {f"{spec.name}.usda" for spec in specs}
                others = sorted(p.name for p in folder.iterdir() if p.suffix.lower() in (".usd", ".usda", ".usdc")
                                and p.name not in names and not p.name.startswith("."))
        except OutputError as exc:
            return fail(str(exc))
        try:
            if args.suite is None:
                path = procedural.write_cavity(args.kind, args.seed, args.out, meters_per_unit=meters_per_unit,
                                               up_axis=up_axis)
                print(f"wrote {path} ({args.kind}, seed {args.seed}, metersPerUnit {meters_per_unit:g}, "
                      f"up axis {up_axis})")
                return 0
            for spec in specs:
                path = spec.write(folder)
                print(f"wrote {path} ({spec.kind}, seed {spec.seed}, metersPerUnit {spec.meters_per_unit:g}, "
                      f"up axis {spec.up_axis})", flush=True)
        except RuntimeError as exc:  # a seed with no valid draw (none is known)
            return fail(f"--seed {args.seed}: {exc}")
        except (OSError, ValueError) as exc:
            return fail(f"--out {args.out}: {exc}")
    print(f"suite '{args.suite}': {len(specs)} cavities in {args.out}")
    if others:
        print(f"  note: {args.out} also holds {len(others)} other stage{'' if len(others) == 1 else 's'} ("
              f"{', '.join(others[:5])}{', …' if len(others) > 5 else ''}): 'benchmark run --suite {args.out}' would "
              f"score {'it' if len(others) == 1 else 'them'} too")
    return 0
