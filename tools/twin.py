"""``hemosuction experiment twin``'s work: the twin experiment's runs journaled, summarised and tabled (issue 17).

Each run (a mode of ``mpc.twin`` with a seed) is one journal record (``twin.jsonl``, resumable as the other
experiments); ``summarise`` gives per mode the mean ± std of the truth's residual, τ50, τ90, the final bleed-rate
and adhesion estimates (with the true values) and the correction's share of the control time, and for the correcting modes the fraction of the gap
between no correction (b) and the oracle (a) that they close; ``format_twin`` prints it as Markdown.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from .experiment import Journal, journal_config, write_json

GAP_MODES = ("masks", "identify", "oracle-k", "known")
"""The modes whose share of the (b) − (a) residual gap is reported."""


def twin_config(scene_ref: str, settings: dict, device: str, twin, policy: str, camera: dict,
                content: str | None = None) -> dict:
    """What every record of a twin journal shares (the experiment's config plus the truth's physics and camera);
    ``content``: the scene's fingerprint (``experiment.scene_content``)."""
    config = journal_config("twin", scene_ref, settings, device, content)
    config.update({"twin": dataclasses.asdict(twin), "policy": policy, "camera": camera})
    return config


TWIN_RECORD_NEEDS = ("mode", "seed", "residual", "tau50", "tau90", "rate_estimates", "true_rate", "image_error",
                     "wall_time", "corrections")
"""The fields of a twin run's record that its table reads."""


def twin_record_problem(record: dict) -> str | None:
    """What is wrong with a twin run's record read back from its journal (``Journal(check=)``), in the fields its
    table reads (``TWIN_RECORD_NEEDS``), or None."""
    from .experiment import finite_number as number

    absent = [name for name in TWIN_RECORD_NEEDS if name not in record]
    if absent:
        return f"it has no {', '.join(absent)}"
    if not isinstance(record["mode"], str):
        return f"its mode {record['mode']!r} is not text"
    if not isinstance(record["seed"], int) or isinstance(record["seed"], bool):
        return f"its seed {record['seed']!r} is not an integer"
    if record["residual"] is not None and not number(record["residual"]):
        return f"its residual {record['residual']!r} is not a number"
    for name in ("rate_estimates", "image_error"):
        if not isinstance(record[name], list) or not all(number(v) for v in record[name]):
            return f"its {name} is not a list of numbers"
    if not isinstance(record["wall_time"], dict) or not all(number(v) for v in record["wall_time"].values()):
        return "its wall_time is not an object of numbers"
    if not isinstance(record["corrections"], list) or not all(isinstance(c, dict) for c in record["corrections"]):
        return "its corrections are not a list of objects"
    return None


def open_journal(out: Path, config: dict) -> Journal:
    return Journal(Path(out) / "twin.jsonl", config, check=twin_record_problem)


def run_key(mode: str, seed: int) -> str:
    return f"{mode}/seed{seed}"


def _stats(values: list) -> dict:
    have = [float(v) for v in values if v is not None]
    if not have:
        return {"mean": None, "std": None, "n": 0, "of": len(values)}
    return {"mean": float(np.mean(have)), "std": float(np.std(have)), "n": len(have), "of": len(values)}


def correction_share(record: dict) -> float:
    """The corrections' time during the control loop over the controller's own time in it without them (its
    policy's steps and its simulation's, the truth's steps and frames left out): what correcting every
    ``correct_every`` steps adds to a control step. (Records written before ``truth`` was kept have the truth's
    time in ``control``; those before ``first_correction`` was kept counted t0's correction in ``correction`` and
    took it from ``control``; its time is that correction's own.)"""
    wall = record["wall_time"]
    if "first_correction" in wall:
        during, rest = wall["correction"], wall["control"] - wall.get("truth", 0.0)
    else:
        first = record["corrections"][0]["seconds"] if record["corrections"] else 0.0
        during, rest = wall["correction"] - first, wall["control"] + first
    return during / rest if rest > 0 else 0.0


RATE_CHECK_STEP = 50
"""Issue 17's check of the bleed-rate estimate: after this many control steps [steps]."""


def rate_after(record: dict, steps: int = RATE_CHECK_STEP) -> float | None:
    """The bleed-rate estimate a run (``identify``) held after ``steps`` control steps: the one the last update at
    or before that step gave (the scene's rate before any), None for a run without estimates or shorter than that."""
    estimates = record.get("rate_estimates") or []
    if not estimates or len(record.get("remaining", [])) - 1 < steps:
        return None
    # One estimate per in-loop correction that was not skipped, in order, after the scene's own rate (and the
    # fill's, at t0, where it was watched).
    done = [c["step"] for c in record.get("corrections", []) if c["step"] > 0 and "skipped" not in c]
    k = sum(1 for step in done if step <= steps) + (1 if "rate" in (record.get("fill") or {}) else 0)
    return float(estimates[min(k, len(estimates) - 1)])


def summarise(records: list[dict], modes: list[str], *, paired: bool = False) -> dict:
    """Per mode: residual, τ50, τ90 (mean, std, how many runs reached it), final rate and adhesion estimates (and
    the true values), correction share. (Records written before the adhesion was identified have no adhesion.)

    The gap closed: (b − this) / (b − a) of the mean residual where the gap b − a exceeds both runs' seed spread
    (so never from one seed, whose spread is 0: ``one_seed``).
    ``paired`` (every mode of a seed from one start, ``experiment twin --shared-start``): from the seeds' own
    differences, mean(b_s − this_s) / mean(b_s − a_s) over the seeds that have all three, wherever the mean gap is
    positive, with the gap's standard error (each pair shares its start, so what they share cancels; the seeds'
    gaps scatter, so a share of a gap within about two standard errors of 0 says little: the table shows both)."""
    out = {}
    for mode in modes:
        mine = [r for r in records if r["mode"] == mode]
        if not mine:
            continue
        share = [correction_share(r) for r in mine]
        out[mode] = {
            "runs": len(mine),
            "residual": _stats([r["residual"] for r in mine]),
            "tau50": _stats([r["tau50"] for r in mine]),
            "tau90": _stats([r["tau90"] for r in mine]),
            "rate_estimate": _stats([r["rate_estimates"][-1] if r["rate_estimates"] else None for r in mine]),
            "rate_estimate_50": _stats([rate_after(r) for r in mine]),
            "true_rate": mine[0]["true_rate"],
            "adhesion_estimate": _stats([r["adhesion_estimates"][-1] if r.get("adhesion_estimates") else None
                                         for r in mine]),
            "true_adhesion": mine[0].get("true_adhesion"),
            "image_error": _stats([float(np.mean(r["image_error"])) if r["image_error"] else None for r in mine]),
            "correction_share": _stats(share),
        }
    if paired and "oracle" in out and "open" in out:
        by = {(r["mode"], int(r["seed"])): float(r["residual"]) for r in records}
        seeds = sorted({s for m, s in by if m == "oracle"} & {s for m, s in by if m == "open"})
        gaps = np.array([by["open", s] - by["oracle", s] for s in seeds])
        gap, spread = float(np.mean(gaps)), float(np.std(gaps))
        se = float(np.std(gaps, ddof=1) / np.sqrt(len(gaps))) if len(gaps) > 1 else float("nan")
        resolved = gap > 1e-9 and len(gaps) > 1  # one seed's gap has no spread to be judged by
        for mode in GAP_MODES:
            if mode in out:
                mine = [s for s in seeds if (mode, s) in by]  # the gap over this row's own seeds
                own = np.array([by["open", s] - by["oracle", s] for s in mine])
                own_gap = float(np.mean(own)) if mine else gap
                own_se = float(np.std(own, ddof=1) / np.sqrt(len(own))) if len(own) > 1 else float("nan")
                closed = float(np.mean([by["open", s] - by[mode, s] for s in mine]) / own_gap) \
                    if resolved and len(mine) > 1 and own_gap > 1e-9 else None
                out[mode].update(gap=own_gap, gap_spread=float(np.std(own)) if mine else spread, gap_se=own_se,
                                 gap_closed=closed, paired=True, one_seed=len(mine) < 2, gap_seeds=len(mine))
    elif "oracle" in out and "open" in out:
        a, b = out["oracle"]["residual"], out["open"]["residual"]
        gap = b["mean"] - a["mean"]
        one_seed = min(out["oracle"]["runs"], out["open"]["runs"]) < 2  # a spread of 0: any gap would pass
        resolved = gap > max(a["std"], b["std"], 1e-9) and not one_seed
        for mode in GAP_MODES:
            if mode in out:
                out[mode]["gap"], out[mode]["one_seed"] = gap, one_seed
                out[mode]["gap_closed"] = (b["mean"] - out[mode]["residual"]["mean"]) / gap if resolved else None
    return out


def _cell(stat: dict, scale: float = 1.0, digits: int = 1) -> str:
    if stat["mean"] is None:
        return "–"
    text = f"{stat['mean'] * scale:.{digits}f}"
    if stat["n"] > 1:  # one value has no spread: no "± 0.0", as the experiments' tables print it
        text += f" ± {stat['std'] * scale:.{digits}f}"
    return text + (f" ({stat['n']}/{stat['of']})" if stat["n"] < stat["of"] else "")


def _image_error_digits(stat: dict) -> int:
    """Whole per cent, or one decimal under 10 %: an oracle's 8-bit rounding (0.47 %) is not "0 %"."""
    return 1 if stat["mean"] is not None and stat["mean"] < 0.1 else 0


LABELS = {"oracle": "(a) oracle: the true state", "open": "(b) no correction", "masks": "(c) correction from frames",
          "identify": "(d) correction + bleed rate + adhesion", "oracle-k": "(a′) the true state every K steps",
          "known": "(d*) correction, the truth's physics and bleed known"}


GAP_LEGEND = ("gap closed: (b − this) / (b − a) of the residual, shown where the gap b − a exceeds both runs' seed "
              "spread.")
PAIRED_GAP_LEGEND = ("gap closed, paired (every mode of a seed from the oracle's start): mean(b − this) / mean(b − a) "
                     "over the seeds this row has, of the gap b − a [points] over them (its mean ± its standard error over the seeds; a "
                     "share of a gap within about two standard errors of 0 says little), shown where the gap is "
                     "positive.")
SPREAD_LEGEND = ("± is the standard deviation over the seeds, of the population (ddof 0; those of `experiment "
                 "table` and `benchmark report` are the sample's, ddof 1).")
LEGEND = (
    "Scored on the truth. " + SPREAD_LEGEND + " residual: its blood left below y_goal at the end, as a fraction of "
    "t0's; τ50 / τ90: steps "
    "from t0 until 50 % / 90 % was removed ('(k/N)': reached by k of N runs). gap closed: (b − this) / (b − a) of the "
    "residual, shown where the gap b − a exceeds both runs' seed spread. image error: |D_sim − D_seen|₁ / |D_seen|₁ "
    "of the controller's picture against the frame, just before each correction (every K steps for (a), (b); (a)'s "
    "is the frame's 8-bit rounding). bleed rate: the estimate after 50 control steps / at the end [particles / step]. "
    "adhesion: the estimate of "
    "the adhesion to the tissue at the end [cm/s^2], identified from the frames by descending the image loss of a "
    "replay of the last K steps (mpc.AdhesionEstimator). correction share: the corrections' time (identification "
    "included) during the control loop over the controller's own time in the loop without them (its policy and its "
    "simulation; the truth's steps and frames left out).")


def format_twin(summary: dict, title: str, *, paired: bool | None = None) -> str:
    """The summary as a Markdown table; ``paired``: its legend explains the paired gap (default: if the summary
    has one)."""
    lines = [f"**{title}**", "",
             "| run | residual [%] | τ50 | τ90 | gap closed | image error | bleed rate at 50 / end | adhesion [cm/s²] | "
             "correction share |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for mode, s in summary.items():
        gap = s.get("gap_closed")
        at50 = s.get("rate_estimate_50")
        at50 = "–" if at50 is None or at50["mean"] is None else _cell(at50, digits=2)
        rate = "–" if s["rate_estimate"]["mean"] is None else (
            f"{at50} / {_cell(s['rate_estimate'], digits=2)} (true {s['true_rate']:g})")
        adhesion = s.get("adhesion_estimate")
        adhesion = "–" if adhesion is None or adhesion["mean"] is None else (
            f"{_cell(adhesion, digits=0)} (true {s['true_adhesion']:g})")
        if s.get("one_seed"):
            gap_text = "– (one seed: no spread to judge the gap by)"
        elif s.get("paired"):
            of = f"gap {s['gap'] * 100:.1f} ± {s['gap_se'] * 100:.1f}"
            gap_text = f"{gap * 100:.0f} % of the {of}" if gap is not None else f"– ({of})"
        elif gap is not None:
            gap_text = f"{gap * 100:.0f} %"
        elif "gap" in s:
            gap_text = "– (gap within spread)"
        else:
            gap_text = "–"
        label = LABELS.get(mode, mode)
        if mode == "identify" and adhesion == "–":  # built with adhesion_prior 0: the bleed rate alone
            label = "(d) correction + bleed rate"
        lines.append(f"| {label} | {_cell(s['residual'], 100.0)} | {_cell(s['tau50'], digits=0)} | "
                     f"{_cell(s['tau90'], digits=0)} | {gap_text} | "
                     f"{_cell(s['image_error'], 100.0, _image_error_digits(s['image_error']))} % | {rate} | {adhesion} | "
                     f"{_cell(s['correction_share'], 100.0)} % |")
    if paired is None:
        paired = any(s.get("paired") for s in summary.values())
    legend = LEGEND.replace(GAP_LEGEND, PAIRED_GAP_LEGEND) if paired else LEGEND
    if all(s["residual"]["n"] <= 1 for s in summary.values()):  # no ± in the table to explain
        legend = legend.replace(SPREAD_LEGEND, "One seed: no spread (±) is given.")
    lines += ["", legend]
    return "\n".join(lines)


MODE_FLAGS = {"oracle": "(a) oracle", "open": "(b) open", "masks": "(c) masks", "identify": "(d) identify",
              "oracle-k": "(a′) oracle-k", "known": "(d*) known"}
"""Each row's mode, as ``--modes`` names it."""


def settings_line(config: dict, modes: list[str] | None = None) -> str | None:
    """The truth, the correction and the episode's settings of a twin journal's ``config``, and the flags of
    ``modes`` (default all), in one line (None for a config without them)."""
    twin, settings = config.get("twin"), config.get("settings")
    if not isinstance(twin, dict) or not isinstance(settings, dict):
        return None
    episode = ", ".join(f"{k} {settings[k]}" for k in ("warmup", "steps", "horizon", "iterations", "start_samples",
                                                         "lookahead") if k in settings)
    identify = "" if "identify" not in (modes or ["identify"]) else (
        f"; (d): adhesion prior {twin.get('adhesion_prior', 0):g} cm/s², {twin.get('adhesion_trials')} trials"
        if twin.get("adhesion_prior") else "; (d): the adhesion not identified (adhesion prior 0)")
    shown = [MODE_FLAGS[m] for m in (modes or MODE_FLAGS) if m in MODE_FLAGS]
    return (f"Truth: adhesion {twin.get('adhesion', 0):g} cm/s², XSPH viscosity {twin.get('xsph_viscosity', 0):g}, "
            f"bleed ×{twin.get('bleed_factor', 1):g}; walls' normals {twin.get('wall_normals', 'cell')} in both; a frame "
            f"every {twin.get('correct_every')} steps{identify}; policy {config.get('policy', 'mpc')}; {episode}; "
            f"device {config.get('device')}. Runs (`--modes`): " + ", ".join(shown) + ".")


def write_twin(out: Path, *, scene: str, config: dict, records: list[dict], modes: list[str]) -> dict:
    """``twin.json`` (config, summary, records) and ``twin.md`` (the table) in ``out``, each written atomically."""
    from .outputs import atomic_path

    paired = bool(config.get("shared_start"))
    summary = summarise(records, modes, paired=paired)
    seeds = sorted({int(r["seed"]) for r in records})
    runs = {mode: s["runs"] for mode, s in summary.items()}
    if len(set(runs.values())) > 1:  # a folder extended for some modes only: each row is over its own seeds
        counted = (f"{len(seeds)} seeds, each row over its own (" + ", ".join(f"{m} {n}" for m, n in runs.items())
                   + "), mean ± std")
    else:
        counted = "1 seed" if len(seeds) == 1 else f"{len(seeds)} seeds, mean ± std"
    title = f"{scene}: twin experiment, " + counted + (
        "; every mode of a seed from the oracle's start" if config.get("shared_start") else "") + (
        "; (d) with the suction metered" if config.get("twin", {}).get("metered_suction") and "identify" in summary
        else "") + (
        f"; (d) watching the fill's last {fill} steps" if (fill := config.get("twin", {}).get("fill_window"))
        and "identify" in summary else "")
    table = format_twin(summary, title, paired=paired)
    if (setup := settings_line(config, list(summary))) is not None:  # what the runs were, under the title
        head, rest = table.split("\n", 1)
        table = f"{head}\n\n{setup}\n{rest}"
    write_json(Path(out) / "twin.json", {"config": config, "summary": summary, "records": records})
    with atomic_path(Path(out) / "twin.md") as tmp:
        tmp.write_text(table + "\n", encoding="utf-8")
    return {"summary": summary, "table": table}


__all__ = ["GAP_MODES", "MODE_FLAGS", "format_twin", "open_journal", "run_key", "settings_line", "summarise",
           "twin_config", "write_twin"]
