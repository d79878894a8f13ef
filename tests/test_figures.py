"""`isac-ota figures --quick`: all seven PNGs, figures.json with finite numbers, robust small-scale trends."""
import argparse
import json
import math

import pytest

from isac_ota.analysis import figures

FIGS = ("fig3", "fig4", "fig5", "fig6", "fig7", "fig8", "fig9")


def _finite(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("figs")
    p = argparse.ArgumentParser()
    figures.add_arguments(p)
    args = p.parse_args(["--out", str(out), "--quick", "--jobs", "2", "--no-progress"])
    rc = figures.run(args)
    with open(out / "figures.json") as fh:
        doc = json.load(fh)
    return rc, out, doc


@pytest.mark.timeout(600)  # the fixture's runs count; ~15 s once the fast solver takes ms
def test_quick_writes_every_figure_and_json(quick):
    rc, out, doc = quick
    assert rc == 0, doc["meta"]["errors"]
    for name in FIGS:
        png = out / figures.FIG_NAMES[name]
        assert png.exists() and png.stat().st_size > 5000, png
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert name in doc
    meta = doc["meta"]
    assert meta["quick"] and meta["uavs"] == 6 and not meta["errors"]
    assert meta["scenario_base"]["swarm"]["uavs"] == 6
    assert "paper_stated" in doc and doc["runs"]


def test_quick_numbers_are_finite(quick):
    _, _, doc = quick
    f3 = doc["fig3"]
    # ISAC-OTA and Tx-power OTA at each Fig. 3 Nr, then LQR
    assert [(x["controller"], x.get("antennas")) for x in f3["series"]] == \
        [(c, nr) for nr in doc["meta"]["fig3_antennas"] for c in ("isac-ota", "txpower-ota")] + [("lqr", None)]
    for s in f3["series"]:
        assert len(s["state_error"]) == len(f3["time_s"]) == doc["meta"]["periods"]
        assert all(_finite(v) for v in s["state_error"]), s["label"]
    assert all(_finite(v) for v in doc["fig4"]["mean_abs_state_error"])
    assert _finite(doc["fig4"]["lqr_mean_abs_state_error"])
    assert all(_finite(v) for v in doc["fig6"]["sensing_error_ul_rad"])
    for s5, s7 in zip(doc["fig5"]["series"], doc["fig7"]["series"]):
        for v5, v7, st in zip(s5["mean_abs_state_error"], s7["sensing_error_dl_rad"], s5["status"]):
            if st == "ok":          # an infeasible gamma_SNR is a gap (null), never a number
                assert _finite(v5) and _finite(v7)
            else:
                assert st == "infeasible" and v5 is None and v7 is None
        assert any(st == "ok" for st in s5["status"])
    f8 = doc["fig8"]
    assert f8["status"] == "ok" and len(f8["actual_xy"]) == 4 == len(f8["reference_xy"])
    assert all(_finite(c) for path in f8["actual_xy"] for pt in path for c in pt)
    f9 = doc["fig9"]
    assert len(f9["grid_rad"]) == len(f9["uplink_db"]) == len(f9["downlink_db"])
    assert all(_finite(v) for v in f9["uplink_db"] + f9["downlink_db"])
    assert abs(f9["alpha_o_rad"] - 0.7854) < 1e-3


def test_quick_trends(quick):
    """Robust at N=6: with Nr > N the uplink can null the UAVs (sensing error falls by orders of
    magnitude) and W_R inverts the channel (state error falls to LQR's); with Nr < N neither."""
    _, _, doc = quick
    f4, f6 = doc["fig4"], doc["fig6"]
    N = doc["meta"]["uavs"]
    nr = f4["antennas"]
    lo = [i for i, m in enumerate(nr) if m < N]
    hi = [i for i, m in enumerate(nr) if m > N]
    assert lo and hi
    ul = f6["sensing_error_ul_rad"]
    assert max(ul[i] for i in hi) < 0.1 * min(ul[i] for i in lo)
    assert ul[-1] < 0.01
    e = f4["mean_abs_state_error"]
    assert max(e[i] for i in hi) < min(e[i] for i in lo)
    assert e[-1] < 1.05 * f4["lqr_mean_abs_state_error"] + 1e-9
    # Fig. 3: with Nr > N ISAC-OTA ends closer to the reference than the Tx-power reconstruction
    s = {x["controller"] + str(x.get("antennas")): x for x in doc["fig3"]["series"]}
    big = max(doc["meta"]["fig3_antennas"])
    assert s[f"isac-ota{big}"]["final_state_error"] < s[f"txpower-ota{big}"]["final_state_error"]


def test_quick_marks_gamma_above_the_snr_cap_infeasible(quick):
    """gamma_SNR = 50 dB exceeds the cap beta^2 Nt^2 P_BS / sigma^2 (~43 dB) at Nt = 4: a gap, not a number."""
    _, _, doc = quick
    s4 = next(s for s in doc["fig5"]["series"] if s["antennas"] == 4)
    g = doc["fig5"]["gamma_snr_db"]
    assert s4["status"][g.index(50.0)] == "infeasible"
    assert s4["mean_abs_state_error"][g.index(50.0)] is None
    assert doc["meta"]["infeasible"]


def test_paper_scale_plan():
    """The default invocation plans the paper's runs: N=50, 12 s, Nr 10..60, gamma 10..70 dB."""
    p = argparse.ArgumentParser()
    figures.add_arguments(p)
    plan = figures.make_plan(p.parse_args(["--out", "unused"]))
    assert plan.uavs == 50 and plan.periods == 600 and plan.paths_periods == 1500
    assert plan.antennas == [10, 20, 30, 40, 50, 60] and plan.gamma_antennas == [30, 60]
    assert plan.gammas == [10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0]
    assert plan.base["downlink.mode"] == "sca" and plan.base["downlink.solver"] == "fast"
    keys = set(plan.runs)
    assert {"lqr_s1", "txpower_nr30_s1", "txpower_nr60_s1", "paths_nr60_g20_s1", "isac_nr10_g20_s1",
            "isac_nr60_g70_s1"} <= keys
    # Fig. 4 runs, Fig. 5 runs (two shared), LQR, Tx-power at Nr = 30 and 60, paths
    assert len(keys) == 6 + 2 * 7 - 2 + 1 + 2 + 1
    assert not plan.skipped


def test_quick_labels_what_solved_each_point(quick):
    """Figs. 4/5 points carry the downlink methods' period counts (one per period and seed)."""
    _, _, doc = quick
    K = doc["meta"]["periods"]
    for counts in doc["fig4"]["solved_by"]:
        assert counts and sum(counts.values()) == K
        assert set(counts) <= {"snr-free", "p21-dual", "sca", "time-limit"}
    for s5 in doc["fig5"]["series"]:
        for counts, st in zip(s5["solved_by"], s5["status"]):
            assert (counts is not None) == (st == "ok")
    assert figures.solver_label({"snr-free": 59, "p21-dual": 41}) == "S59 D41"
    assert figures.solver_label({"p21-dual": 999, "sca": 1}) == "D100 A<1"
    assert figures.solver_label({"sca (cvxpy)": 1}) == "A*100" and figures.solver_label(None) == ""
    assert not doc["meta"]["skipped"]


@pytest.mark.timeout(300)
def test_ideal_downlink_drops_the_degenerate_figures(tmp_path):
    """Ideal downlink: no gamma sweep, no Fig. 5 (gamma_SNR changes nothing) and no Fig. 7 (no echo);
    a stale PNG of theirs is removed."""
    (tmp_path / figures.FIG_NAMES["fig7"]).write_bytes(b"old")
    p = argparse.ArgumentParser()
    figures.add_arguments(p)
    args = p.parse_args(["--out", str(tmp_path), "--quick", "--jobs", "1", "--no-progress", "--downlink", "ideal",
                         "--periods", "40", "--antennas", "4,9"])
    assert figures.run(args) == 0
    doc = json.loads((tmp_path / "figures.json").read_text())
    assert set(doc["meta"]["skipped"]) == {"fig5", "fig7"}
    assert doc["fig5"]["skipped"] and doc["fig7"]["skipped"]
    assert not (tmp_path / figures.FIG_NAMES["fig5"]).exists() and not (tmp_path / figures.FIG_NAMES["fig7"]).exists()
    for name in ("fig3", "fig4", "fig6", "fig8", "fig9"):
        assert (tmp_path / figures.FIG_NAMES[name]).exists()
    assert doc["meta"]["gamma_snr_db"] == [doc["meta"]["gamma_default_db"]]
    assert all(c is None for c in doc["fig4"]["solved_by"])   # no solver


def test_single_gamma_drops_figs_5_and_7():
    p = argparse.ArgumentParser()
    figures.add_arguments(p)
    plan = figures.make_plan(p.parse_args(["--out", "unused", "--gamma-snr", "20"]))
    assert set(plan.skipped) == {"fig5", "fig7"}
