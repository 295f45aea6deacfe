"""focalsweep optimize: the search space, the CMA-ES search (reproducible, resumable, parallel), its
fabrication constraint, the report and the command line. The searches here are mono (one design
wavelength, so every candidate is rotationally symmetric and its table takes the radial path on the
host: a fraction of a second), at tiny budgets."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from focalsweep.cli import app
from focalsweep.errors import ConfigError
from focalsweep.jsonl import read_records
from focalsweep.optics.designs import load_design, novem_focal
from focalsweep.optimize.protocol import reference_for
from focalsweep.optimize.search import INFEASIBLE, search
from focalsweep.optimize.space import SearchSpace

SWEEP = (50.75, 51.25)
DEPTHS = (1.5, 3.0, 9.0)
MONO = dict(waves_nm=(550.0,), wave_kinds=(1,), wave_span_nm=0.0, sector_repeats=(1,), ring_repeats=(1, 2), phase_orders=(1, 2))


def mono_search(out, **kw):
    args = dict(depths_m=DEPTHS, sensor_range_mm=SWEEP, budget=8, seed=3, channels="mono", window_px=32, popsize=4, verify_k=0)
    args.update(kw)
    space = args.pop("space", SearchSpace(**MONO))
    return search(space, out, **args)


def test_the_start_point_is_the_novem_focal_lens():
    space = SearchSpace()
    n = novem_focal()
    d = space.decode(space.start_point(n))
    assert d.content_hash == n.content_hash  # equal areas, 60 degree twist, 4 pi, no repeats: the paper's lens


def test_the_tri_focal_lens_is_in_the_space_too():
    from focalsweep.optics.designs import tri_focal

    space = SearchSpace()
    t = tri_focal()
    d = space.decode(space.start_point(t))
    assert d.content_hash == t.content_hash  # wave_kinds 1: 550 nm rings
    assert space.wave_kinds == (3, 1) and SearchSpace(waves_nm=(550.0,)).wave_kinds == (1,)
    with pytest.raises(ConfigError, match="wave_kinds"):
        SearchSpace(wave_kinds=(2,))


def test_decoded_designs_follow_the_layout_rules():
    space = SearchSpace()
    rng = np.random.default_rng(0)
    for x in [np.zeros(space.dim), np.ones(space.dim), *rng.random((20, space.dim))]:
        d = space.decode(x)
        fu = d.fusion
        assert fu.n_rings % 3 == 0 and (fu.n_sectors % 3 == 0 or fu.n_sectors == 1)
        focals = sorted({f.focal_length_mm for f in d.foci})
        assert len(focals) == 3 and 0.2 - 1e-9 <= focals[1] - focals[0] <= 0.8 + 1e-9
        assert abs(np.mean(focals) - 50.0) <= 0.3 + 1e-9
        waves = sorted({f.design_wavelength_nm for f in d.foci}, reverse=True)
        for lam, base in zip(waves, (640, 550, 460) if len(waves) == 3 else (550,)):
            assert abs(lam - base) <= 30 + 1e-9
        # ring k carries focal length k mod 3, sector s design wavelength s mod 3
        for r in range(fu.n_rings):
            for s in range(fu.n_sectors):
                f = d.foci[fu.assignment[r * fu.n_sectors + s]]
                assert f.focal_length_mm == focals[r % 3]
        assert d.phase_order in space.phase_orders
        assert fu.sector_twist_deg < 360.0 / fu.n_sectors + 1e-9
        if fu.ring_edges:
            assert np.all(np.diff(fu.ring_edges) > 0) and fu.ring_edges[-1] == 1.0


def test_region_assignments_can_be_searched_too():
    space = SearchSpace(permute_rings=True, permute_sectors=True)
    assert space.names[-2:] == ("ring_order", "sector_order")
    n = novem_focal()
    assert space.decode(space.start_point(n)).content_hash == n.content_hash  # the identity orders
    seen = set()
    for a in np.linspace(0, 1, 12):
        for b in np.linspace(0, 1, 12):
            x = space.start_point(n)
            x[-2:] = a, b
            fu = space.decode(x).fusion
            seen.add(fu.assignment)
            # still a permutation: every (focal length, wavelength) pair once per 3 x 3 block
            assert sorted(fu.assignment) == list(range(9))
    assert len(seen) == 36  # 3! ring orders x 3! sector orders


def test_switched_off_parts_leave_the_vector():
    full = SearchSpace()
    fixed = SearchSpace(free_edges=False, twist=False, wave_span_nm=0, phase_orders=(2,), ring_repeats=(1,),
                        sector_repeats=(1,), shift_mm=0, wave_kinds=(3,))
    assert fixed.names == ("spacing",)
    assert full.dim > fixed.dim
    with pytest.raises(ConfigError, match="nothing to search"):
        SearchSpace(free_edges=False, twist=False, wave_span_nm=0, phase_orders=(2,), ring_repeats=(1,),
                    sector_repeats=(1,), shift_mm=0, spacing_mm=(0.5, 0.5), wave_kinds=(1,))
    with pytest.raises(ConfigError, match="coordinates"):
        fixed.decode([0.1, 0.2])
    with pytest.raises(ConfigError, match="whole numbers"):
        SearchSpace(phase_orders=(0,))


def test_the_search_is_reproducible_and_improves_on_its_start(tmp_path):
    a = mono_search(tmp_path / "a")
    b = mono_search(tmp_path / "b")
    assert [h["x"] for h in a.history] == [h["x"] for h in b.history]
    assert [h["score"] for h in a.history] == pytest.approx([h["score"] for h in b.history], abs=1e-9)
    assert len(a.history) == 8 and a.best_score >= a.start_score
    assert a.best_score == max(h["score"] for h in a.history)
    best = load_design(tmp_path / "a" / "best.toml")  # loadable by every command
    assert best.content_hash == a.best.content_hash
    recs, torn = read_records(tmp_path / "a" / "evaluations.jsonl")
    assert torn == 0 and [r["i"] for r in recs] == list(range(8))


def test_a_killed_search_resumes_from_its_log_to_the_same_result(tmp_path):
    full = mono_search(tmp_path / "full")
    out = tmp_path / "killed"
    mono_search(out)
    log = out / "evaluations.jsonl"
    lines = log.read_text().splitlines(keepends=True)
    log.write_text("".join(lines[:5]) + lines[5][:40])  # killed mid-write of the sixth record
    with pytest.warns(UserWarning, match="incomplete line"):
        res = mono_search(out)
    assert res.reused == 5 and res.evaluated == 3
    assert [h["x"] for h in res.history] == [h["x"] for h in full.history]
    assert res.best_score == pytest.approx(full.best_score, abs=1e-9)
    recs, torn = read_records(log)  # the torn line is dropped; every candidate is in the log once
    assert torn == 0 and [r["i"] for r in recs] == list(range(8))


def test_an_edited_score_in_the_log_is_not_taken_as_one(tmp_path):
    """Each logged evaluation carries a checksum: a record whose score was edited (here to 99 dB,
    which would become best.toml) is evaluated again with the ones after it, said; the result is
    the untouched run's."""
    import json

    full = mono_search(tmp_path / "full")
    out = tmp_path / "edited"
    mono_search(out)
    log = out / "evaluations.jsonl"
    recs = [json.loads(line) for line in log.read_text().splitlines()]
    assert all("sha256" in r for r in recs)
    recs[5]["score"] = recs[5]["merit_db"] = 99.0
    log.write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in recs))
    with pytest.warns(UserWarning, match="evaluation 5 does not match its checksum.*2 after it"):
        res = mono_search(out)
    assert res.reused == 5 and res.evaluated == 3
    assert res.best_score == pytest.approx(full.best_score, abs=1e-9) and res.best_score < 99
    again, torn = read_records(log)
    assert torn == 0 and [r["i"] for r in again] == list(range(8)) and max(r["score"] for r in again) < 99


def test_each_candidate_is_logged_as_it_finishes(tmp_path, monkeypatch):
    from focalsweep.optimize import search as search_mod

    calls = []
    real = search_mod.evaluate

    def counting(design, ctx, device=None):
        calls.append(len(read_records(tmp_path / "run" / "evaluations.jsonl")[0]))
        return real(design, ctx, device=device)

    monkeypatch.setattr(search_mod, "evaluate", counting)
    mono_search(tmp_path / "run", budget=6)
    assert calls == sorted(calls) and len(set(calls)) == len(calls)  # every evaluation saw the one before it logged


def test_a_run_written_before_a_space_field_existed_resumes(tmp_path):
    out = tmp_path / "old"
    mono_search(out)
    run = json.loads((out / "run.json").read_text())
    del run["space"]["permute_rings"]  # as a run written before the field existed (it ran with the default)
    (out / "run.json").write_text(json.dumps(run))
    assert mono_search(out).evaluated == 0


def test_a_folder_of_another_search_is_refused_not_overwritten(tmp_path):
    out = tmp_path / "run"
    mono_search(out)
    before = (out / "evaluations.jsonl").read_text()
    with pytest.raises(ConfigError, match="other settings.*seed"):
        mono_search(out, seed=4)
    assert (out / "evaluations.jsonl").read_text() == before
    stray = tmp_path / "stray"
    stray.mkdir()
    (stray / "evaluations.jsonl").write_text('{"i": 0}\n')
    with pytest.raises(ConfigError, match="no run.json"):
        mono_search(stray)
    assert (stray / "evaluations.jsonl").read_text() == '{"i": 0}\n'
    res = mono_search(out, seed=4, resume=False)  # asked for: starts over there
    assert res.reused == 0 and len(read_records(out / "evaluations.jsonl")[0]) == 8
    mine = tmp_path / "mine"  # the user's own best.toml in a folder no search wrote: kept
    mine.mkdir()
    (mine / "best.toml").write_text("# my lens\n")
    with pytest.raises(ConfigError, match="holds best.toml but no run.json"):
        mono_search(mine)
    assert (mine / "best.toml").read_text() == "# my lens\n" and sorted(p.name for p in mine.iterdir()) == ["best.toml"]


def test_candidates_the_fabrication_cannot_make_are_scored_not_fatal(tmp_path):
    # zones of a 1-order lens at 550 nm and f = 50 mm are ~7 um at the rim: a 4 um minimum feature
    # refuses phase order 1 (below twice it) and allows order 2 (~14 um)
    space = SearchSpace(**{**MONO, "phase_orders": (2, 1)}, min_feature_um=4.0)
    res = mono_search(tmp_path / "fab", space=space, budget=12)
    bad = [h for h in res.history if not h["feasible"]]
    assert bad and all(h["score"] == INFEASIBLE and "finest zone" in h["reason"] for h in bad)
    assert all(h["design"]["phase_order"] == 1 for h in bad)
    assert res.best.phase_order == 2
    with pytest.raises(ConfigError, match="start design cannot be fabricated"):
        mono_search(tmp_path / "fab2", space=SearchSpace(**{**MONO, "phase_orders": (1, 2)}, min_feature_um=4.0),
                    start=novem_focal(phase_order=1))


def test_equal_designs_are_evaluated_once(tmp_path):
    # one discrete choice and a narrow box: rounding gives repeats rarely, so force them with a
    # space whose only coordinate is a two-way choice
    space = SearchSpace(**{**MONO, "ring_repeats": (1,)}, free_edges=False, shift_mm=0, spacing_mm=(0.5, 0.5))
    assert space.names == ("phase_orders",)
    res = mono_search(tmp_path / "dup", space=space, budget=8)
    assert res.evaluated <= 2 + 1  # the start and at most the two choices
    dups = [h for h in res.history if h.get("duplicate_of") is not None]
    assert dups and all(h["score"] == res.history[h["duplicate_of"]]["score"] for h in dups)


def test_parallel_workers_give_the_serial_result(tmp_path):
    serial = mono_search(tmp_path / "s", budget=5)
    par = mono_search(tmp_path / "p", budget=5, workers=2)
    assert [h["x"] for h in par.history] == [h["x"] for h in serial.history]
    assert [h["score"] for h in par.history] == pytest.approx([h["score"] for h in serial.history], abs=1e-9)


def test_a_dask_cluster_gives_the_serial_result(tmp_path):
    distributed = pytest.importorskip("distributed")
    serial = mono_search(tmp_path / "s", budget=5)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, resources={"opencl": 1},
                                  dashboard_address=None, silence_logs=40) as lc, distributed.Client(lc) as client:
        dist = mono_search(tmp_path / "d", budget=5, client=client)
    assert [h["x"] for h in dist.history] == [h["x"] for h in serial.history]
    assert [h["score"] for h in dist.history] == pytest.approx([h["score"] for h in serial.history], abs=1e-9)


@pytest.mark.slow
def test_the_best_candidates_are_re_ranked_by_simulated_captures(tmp_path, monkeypatch):
    from focalsweep.optimize import verify as verify_mod

    calls = []
    real = verify_mod.verify

    def counting(designs, **kw):
        calls.append(len(designs))
        return real(designs, **kw)

    monkeypatch.setattr(verify_mod, "verify", counting)
    out = tmp_path / "v"
    one = dict(depths_m=(3.0,), verify_rows=24, verify_images=1)  # one depth: the ranking logic, at a third of the captures
    res = mono_search(out, verify_k=2, **one)
    # the 2 best by merit, and the start unless it is one of them
    assert len(res.verified) in (2, 3) and any(v["i"] == 0 for v in res.verified)
    best2 = sorted((h for h in res.history if h["feasible"] and h.get("duplicate_of") is None), key=lambda h: -h["score"])[:2]
    assert {h["i"] for h in best2} <= {v["i"] for v in res.verified}
    pick = max(res.verified, key=lambda v: v["verified_db"])
    assert res.best.content_hash == pick["content_hash"] == load_design(out / "best.toml").content_hash
    assert res.merit_best.content_hash == max((h for h in res.history if h["feasible"]), key=lambda h: h["score"])["content_hash"]
    again = mono_search(out, verify_k=2, **one)  # resumed: the log and verify.json reused
    assert again.evaluated == 0 and again.verified == res.verified and calls == [len(res.verified)]
    mono_search(out, verify_k=1, **one)  # other verify settings: the search still resumes
    assert len(calls) == 2


def test_dead_leaves_images_have_natural_statistics():
    from focalsweep.optimize.verify import dead_leaves

    a, b = dead_leaves(64, seed=1), dead_leaves(64, seed=1)
    assert np.array_equal(a, b) and a.shape == (64, 64, 3) and 0 <= a.min() and a.max() <= 1
    c = np.corrcoef(a.reshape(-1, 3).T)
    assert 0.75 < c[0, 1] < 0.99  # colour channels correlated as in photographs
    # scale invariance: the power spectrum falls off close to 1/f^2 (slope -2 +- 0.6 in log-log)
    g = a.mean(axis=-1)
    P = np.abs(np.fft.fft2(g - g.mean())) ** 2
    f = np.hypot(*np.meshgrid(np.fft.fftfreq(64), np.fft.fftfreq(64), indexing="ij"))
    bins = np.logspace(np.log10(2 / 64), np.log10(0.4), 8)
    idx = np.digitize(f, bins)
    fm = [f[idx == k].mean() for k in range(1, 8)]
    pm = [P[idx == k].mean() for k in range(1, 8)]
    slope = np.polyfit(np.log(fm), np.log(pm), 1)[0]
    assert -2.6 < slope < -1.4, slope


def test_bad_settings_get_clear_errors(tmp_path):
    for kw, msg in ((dict(budget=1), "budget"), (dict(over="median"), "over"), (dict(sigma0=2.0), "sigma0"),
                    (dict(workers=0), "workers"), (dict(spread_weight=-1), "spread_weight"), (dict(verify_k=-1), "verify_k"),
                    (dict(sigma=0.0), "sigma")):
        with pytest.raises(ConfigError, match=msg):
            mono_search(tmp_path / "bad", **kw)
    # a refused run leaves nothing that would refuse the corrected retry (a --sigma 0 run once left a run.json)
    assert not (tmp_path / "bad").exists() or not any((tmp_path / "bad").iterdir())


def test_reference_channel_follows_the_design_wavelengths():
    from focalsweep.optics.designs import tri_focal

    assert reference_for(tri_focal()) == "g" and reference_for(novem_focal()) == "all"


@pytest.mark.slow
def test_the_command_writes_a_design_every_command_loads(tmp_path, cli):
    out = tmp_path / "opt"
    r = CliRunner().invoke(app, ["optimize", "--channels", "mono", "--budget", "4", "--no-evaluate", "--verify-k", "0",
                                 "--phase-orders", "1,2", "--sector-repeats", "1", "--wave-span-nm", "0",
                                 "--out", str(out), "--json"])
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    assert rep["search"]["evaluations"] == 4 and rep["best_toml"] == str(out / "best.toml")
    for f in ("best.toml", "report.md", "report.json", "search.png", "lenses.png", "run.json", "evaluations.jsonl"):
        assert (out / f).is_file(), f
    assert "Merit at two PSF presets" in (out / "report.md").read_text()
    table = tmp_path / "best.h5"
    r2 = cli(["psf", out / "best.toml", "--channels", "mono", "--depths-m", "2,4", "--accuracy", "fast", "--window", "16",
              "--no-halo", "--out", table])
    assert r2.code == 0, r2
    r3 = cli(["plot", "search", out / "evaluations.jsonl", "--out", tmp_path / "s.png"])
    assert r3.code == 0 and (tmp_path / "s.png").stat().st_size > 1000


def test_the_command_refuses_bad_input_before_any_work(tmp_path, cli):
    for args, msg in ((["--phase-orders", "2,x"], "whole numbers"), (["--over", "median"], "mean or worst"),
                      (["--depths-m", "9:1.5"], "depths"), (["--budget", "1"], "budget")):
        r = cli(["optimize", "--out", tmp_path / "o", *args])
        assert r.clear_error and msg in r.flat, r
    assert not (tmp_path / "o" / "evaluations.jsonl").exists()


@pytest.mark.slow
def test_the_protocol_scores_lenses_on_the_same_captures(device):
    """The Table 1 protocol as a function: seeded noise (the same captures every run), one score per
    image and depth, and less noise scores higher."""
    from focalsweep.optics.designs import tri_focal
    from focalsweep.optimize.protocol import load_images, protocol_psnr

    imgs = load_images(("astronaut",), 64)
    kw = dict(sensor_range_mm=SWEEP, depths_m=(9.0,), accuracy="fast", device=device,
              solver=dict(iterations_tv=10, iterations_cross=10))
    a = protocol_psnr(tri_focal(), imgs, **kw)
    b = protocol_psnr(tri_focal(), imgs, **kw)
    assert a["per_capture"] == b["per_capture"] and len(a["per_capture"]) == 1
    assert a["reference"] == "g" and np.isfinite([a["tv_db"], a["cross_db"]]).all()
    only_cross = protocol_psnr(tri_focal(), imgs, tv=False, **kw)
    assert only_cross["tv_db"] is None and only_cross["cross_db"] == pytest.approx(a["cross_db"], abs=1e-9)
    noisy = protocol_psnr(tri_focal(), imgs, sigma=0.1, **kw)
    assert noisy["cross_db"] < a["cross_db"] - 1.0
