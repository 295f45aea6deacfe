"""What a search leaves in its folder besides the log: figures, the merit at two PSF presets, and
the Table 1 protocol on the images (report.md, report.json).

- ``search.png``: every candidate's score against the evaluation, the best so far;
- ``lenses.png``: the PSFs of the best design, the start and the paper's tri- and novem-focal
  lenses over depth, and their MTF against depth;
- the merit of those lenses from tables at the ``fast`` and the ``default`` preset (does the
  ranking the search used hold at the more accurate one?);
- the Table 1 protocol (optimize/protocol.py: the same images, depths, noise and solver as
  bench/table1.py) for each lens, on Table 1's images and on a second set of images: the merit is
  image-free, so the search saw neither; both are reported.
"""

from __future__ import annotations

import datetime as _dt
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .runlog import write_output


def _tables(lenses: dict, ctx: dict, accuracy: str, device):
    from ..pipeline import table_builder
    from ..psf.optic import DOEOptic
    from .search import _collected_notes

    out, notes = {}, {}
    for name, d in lenses.items():
        dev = device if not DOEOptic(d).rotationally_symmetric else None
        b = table_builder(d, tuple(ctx["sensor_range_mm"]), sensor=ctx["sensor"], channels=ctx["channels"], accuracy=accuracy,
                          window_px=ctx["window_px"], device=dev)
        with _collected_notes() as notes[name]:
            out[name] = b.table(list(ctx["depths_m"]))
    return out, notes


def write_report(result, *, device, tri, novem, evaluate: bool = True, rows: int = 256, eval_accuracy: str = "default",
                 command: str | None = None, progress: Callable[[str], None] | None = None) -> dict:
    """Write ``search.png``, ``lenses.png``, ``report.md`` and ``report.json`` into the search's folder.

    Parameters
    ----------
    result : SearchResult
        A finished search (its ``out`` is the folder).
    device : Device
        OpenCL device for the 2D tables and the solves.
    tri, novem : LensDesign
        The paper's lenses for the same sweep (the references).
    evaluate : bool
        Run the Table 1 protocol (minutes: 2 image sets x 3 depths x 2 solves per lens).
    rows : int
        Image rows of the protocol (bench/table1.py: 256).
    eval_accuracy : str
        PSF preset of the protocol's tables and renders.
    command : str, optional
        The command line that ran the search (written into the report).
    progress : callable, optional
        Told what runs now.

    Returns
    -------
    dict
        What report.json holds.
    """
    from ..figures import save_png
    from ..plots import compare_lenses
    from ..run_plots import search_progress
    from .merit import lens_merit

    say = progress or (lambda _t: None)
    out = Path(result.out)
    run = json.loads((out / "run.json").read_text())
    ctx = run["context"]
    save_png(search_progress(result.history), out / "search.png")
    lenses = {"optimized": result.best, "tri-focal": tri, "novem-focal": novem}
    if result.merit_best is not None and result.merit_best.content_hash != result.best.content_hash:
        lenses["merit's best"] = result.merit_best  # what the merit alone would have picked
    merits: dict = {}
    tables_fast: dict = {}
    psf_notes: dict = {}
    for acc in ("fast", "default"):
        say(f"merit at the {acc} preset")
        tabs, psf_notes[acc] = _tables(lenses, ctx, acc, device)
        merits[acc] = {n: lens_merit(t, sigma=ctx["sigma"], over=ctx["over"])["merit_db"] for n, t in tabs.items()}
        if acc == "fast":
            tables_fast = tabs
    save_png(compare_lenses(tables_fast), out / "lenses.png")
    protocol = _protocol(lenses, ctx, rows, eval_accuracy, device, say) if evaluate else {}
    rep = {
        "date": str(_dt.date.today()), "device": device.describe() if device is not None else None, "command": command,
        "search": _search_summary(result, run, ctx),
        "best": result.best.to_dict(), "best_hash": result.best.content_hash, "merit_db": merits, "psf_notes": psf_notes,
        "protocol": protocol, "protocol_rows": rows, "protocol_accuracy": eval_accuracy,
        "verified": result.verified, "verify": run.get("verify"),
        "history_designs": {str(v["i"]): result.history[v["i"]]["design"] for v in result.verified},
    }
    write_output(out, "report.json", json.dumps(rep, indent=2, default=str) + "\n")
    write_output(out, "report.md", _markdown(rep, ctx))
    return rep


def _protocol(lenses: dict, ctx: dict, rows: int, accuracy: str, device, say) -> dict:
    """TV and TV + cross PSNR of every lens on the Table 1 protocol, for Table 1's and held-out images."""
    from .protocol import HELD_OUT_IMAGES, TABLE1_IMAGES, load_images, protocol_psnr

    protocol: dict = {}
    for label, names in (("Table 1 images", TABLE1_IMAGES), ("held-out images", HELD_OUT_IMAGES)):
        imgs = load_images(names, rows)
        protocol[label] = {"images": list(names)}
        for n, d in lenses.items():
            r = protocol_psnr(d, imgs, sensor_range_mm=ctx["sensor_range_mm"], depths_m=ctx["depths_m"],
                              accuracy=accuracy, device=device, progress=say)
            protocol[label][n] = {"tv_db": r["tv_db"], "cross_db": r["cross_db"], "per_capture": r["per_capture"]}
    return protocol


def _search_summary(result, run: dict, ctx: dict) -> dict:
    """The search's counts, scores and times (report.json's ``search``)."""
    feasible = sum(1 for h in result.history if h.get("feasible"))
    noted = [h for h in result.history if h.get("notes")]
    own = [h for h in result.history if h.get("duplicate_of") is None]  # each evaluated once, here or in a run resumed
    by_path = {p: [h["seconds"] for h in own if h.get("path") == p] for p in ("2d", "radial")}
    return {"evaluations": len(result.history), "evaluated": result.evaluated, "from_log": result.reused,
            "duplicates": sum(1 for h in result.history if h.get("duplicate_of") is not None),
            "infeasible": len(result.history) - feasible, "wall_s": result.wall_s,
            "start_score_db": result.start_score, "best_score_db": result.best_score, "seed": run["seed"],
            "merit_best_db": max(h["score"] for h in result.history if h.get("feasible")),
            "budget": run["budget"], "accuracy": ctx["accuracy"], "with_psf_notes": len(noted),
            "logged_evaluation_s": float(sum(h["seconds"] for h in own)),
            "seconds_per_candidate": {p: float(np.median(v)) for p, v in by_path.items() if v},
            "psf_notes_example": noted[0]["notes"][:2] if noted else []}


def _markdown(rep: dict, ctx: dict) -> str:
    s, b = rep["search"], rep["best"]
    fu = b["fusion"]
    focals = sorted({f["focal_length_mm"] for f in b["foci"]})
    waves = sorted({f["design_wavelength_nm"] for f in b["foci"]}, reverse=True)
    lines = [
        "# Fusion-scheme search", "",
        f"- date {rep['date']}; device {rep['device']}",
    ] + ([f"- command: `{rep['command']}`"] if rep.get("command") else []) + [
        f"- depths {', '.join(f'{d:g}' for d in ctx['depths_m'])} m; sensor {ctx['sensor']} "
        f"{ctx['sensor_range_mm'][0]:g}-{ctx['sensor_range_mm'][1]:g} mm; merit: expected Wiener PSNR ({ctx['over']} over "
        f"depth, σ = {ctx['sigma']}, {ctx['window_px']} px kernels) − {ctx['spread_weight']:g} x depth spread",
        f"- CMA-ES, seed {s['seed']}, budget {s['budget']}: {s['evaluations']} candidates, {s['evaluated']} evaluated here, "
        f"{s['from_log']} taken from the log, {s['duplicates']} duplicates, {s['infeasible']} not fabricable; "
        f"{s['wall_s']:.0f} s in this process ({s['evaluated'] / max(s['wall_s'], 1e-9):.2f} evaluations/s) at the "
        f"{s['accuracy']} preset; the log's evaluations took {s['logged_evaluation_s']:.0f} s in all (median per candidate: "
        + ", ".join(f"{p} path {v:.1f} s" for p, v in s["seconds_per_candidate"].items()) + ")",
        f"- merit: start {s['start_score_db']:.3f} dB, best found {s['merit_best_db']:.3f} dB "
        f"({s['merit_best_db'] - s['start_score_db']:+.3f} dB), the picked design's {s['best_score_db']:.3f} dB",
        f"- {s['with_psf_notes']} candidates' tables came with notes from the PSF engine (in evaluations.jsonl)"
        + (f", e.g. “{s['psf_notes_example'][0]}”" if s["psf_notes_example"] else ""), "",
        "## Best design (best.toml)", "",
        f"- focal lengths {' / '.join(f'{f:g}' for f in focals)} mm; design wavelengths {' / '.join(f'{w:g}' for w in waves)} nm",
        f"- {fu['n_rings']} rings x {fu['n_sectors']} sectors ({fu['scheme']}), twist {fu['sector_twist_deg']:g}°, "
        f"ring edges {', '.join(f'{e:.3f}' for e in fu['ring_edges']) or 'equal area'}",
        f"- phase order {b['phase_order']} ({2 * b['phase_order']}π), {b['levels']} levels; content hash {rep['best_hash']}", "",
    ]
    if rep.get("verified"):
        v = rep["verify"]
        lines += [f"## The pick: the {v['k']} best candidates by merit and the start, by simulated captures of "
                  f"{v['images']} dead-leaves images ({v['rows']} rows, TV + cross-channel, {ctx['accuracy']} preset)", "",
                  "| candidate | design | merit [dB] | simulated [dB] |", "|---|---|---|---|"]
        top = max(rep["verified"], key=lambda r: r["verified_db"])
        for r in rep["verified"]:
            d = rep["history_designs"][str(r["i"])]
            lines.append(f"| {r['i']}{' (start)' if r['i'] == 0 else ''}{' ← picked' if r is top else ''} | "
                         f"{d['fusion']['n_rings']} x {d['fusion']['n_sectors']}, {2 * d['phase_order']}π | {r['score']:.3f} | "
                         f"{r['verified_db']:.3f} |")
        lines += [""]
    lines += [
        "## Merit at two PSF presets [dB]", "",
        "| lens | fast | default |", "|---|---|---|",
    ] + [f"| {n} | {rep['merit_db']['fast'][n]:.3f} | {rep['merit_db']['default'][n]:.3f} |" for n in rep["merit_db"]["fast"]]
    for label, res in rep["protocol"].items():
        lines += ["", f"## Table 1 protocol, {label} ({', '.join(res['images'])}; {rep['protocol_rows']} rows, "
                  f"{rep['protocol_accuracy']} preset) [dB]", "", "| lens | TV | TV + cross-channel |", "|---|---|---|"]
        lines += [f"| {n} | {v['tv_db']:.3f} | {v['cross_db']:.3f} |" for n, v in res.items() if n != "images"]
        if "optimized" in res and "novem-focal" in res:
            lines += ["", f"Optimized over novem-focal: {res['optimized']['cross_db'] - res['novem-focal']['cross_db']:+.3f} dB "
                      f"(TV + cross), {res['optimized']['tv_db'] - res['novem-focal']['tv_db']:+.3f} dB (TV)."]
    lines += ["", "Figures: search.png (score per evaluation), lenses.png (PSFs over depth, MTF against depth)."]
    return "\n".join(lines) + "\n"
