"""PNG plots and the self-contained HTML report of ``isac-ota analyze`` (one run or several overlaid)."""
from __future__ import annotations

import base64
import html
import json
import os

import numpy as np

PLOTS = ("state_error", "paths", "accel", "sensing", "spectra", "snr", "losses", "timing")
DPI = 150


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    plt.rcParams.update({"font.size": 9, "axes.titlesize": 10, "legend.fontsize": 8, "legend.framealpha": 0.8})
    return plt


def _fig(runs, *args, **kw):
    plt = _plt()
    fig, ax = plt.subplots(*args, layout="constrained", **kw)
    return fig, ax


def _caption(fig, runs) -> None:
    """The scenario under the figure (small, left), one line per run when they differ."""
    caps = [ra.scenario_short() for ra in runs]
    if len(set(caps)) == 1:
        lines = [caps[0]] if caps[0] else []
    else:
        lines = [f"{ra.label}: {c}" for ra, c in zip(runs, caps) if c]
    if lines:
        fig.get_layout_engine().set(h_pad=0.08)
        fig.supxlabel("\n".join(lines), fontsize=7, color="0.35", x=0.0, ha="left")


def _save(fig, out_dir: str, name: str, runs=()) -> str:
    if runs:
        _caption(fig, runs)
    path = os.path.join(out_dir, f"{name}.png")
    fig.savefig(path, dpi=DPI)
    _plt().close(fig)
    return path


def _lab(ra, runs, what: str) -> str:
    """Short legend labels: the quantity alone for one run, 'run: quantity' (or the run) when overlaid."""
    if len(runs) == 1:
        return what
    return f"{ra.label}: {what}" if what else ra.label


def _band(ax, t, mean, lo, hi, label, color=None, lw=1.2, ls="-"):
    gaps = bool(np.isnan(mean).any())   # with gaps, a marker keeps an isolated period visible
    line, = ax.plot(t, mean, label=label, color=color, lw=lw, ls=ls, marker="." if gaps else None, ms=2.5)
    if len(t) and np.any(np.nan_to_num(hi - lo) > 0):
        ax.fill_between(t, lo, hi, color=line.get_color(), alpha=0.15, lw=0)
    return line


def plot_state_error(runs, out_dir):
    fig, (a1, a2) = _fig(runs, 2, 1, figsize=(8, 5.5), sharex=True)
    single = len(runs) == 1
    for i, ra in enumerate(runs):
        c = f"C{i}"
        if single:
            for n, s in sorted(ra.uav_err.items())[:50]:
                k, mean, _, _ = s.gapped()
                a1.plot(ra.t(k), mean, lw=0.5, alpha=0.35, color="grey")
        k, mean, lo, hi = ra.err_series.gapped()
        _band(a1, ra.t(k), mean, lo, hi, _lab(ra, runs, "mean over UAVs (band: min..max)" if single else ""), color=c)
        k, mean, lo, hi = ra.pos_err_series.gapped()
        if len(k):
            a2.plot(ra.t(k), mean, color=c, lw=1.2, label=_lab(ra, runs, "mean over UAVs" if single else ""))
    if single and runs[0].uav_err:
        a1.plot([], [], lw=0.5, color="grey", label="one UAV")
    a1.set_yscale("log")
    a2.set_yscale("log")
    a1.set_ylabel("state error\nmean |x − x_ref| (m, m/s)")
    a2.set_ylabel("position error\n|p − p_ref| (m)")
    a2.set_xlabel("time (s)")
    a1.set_title("State error (6 entries: position in m, velocity in m/s) and position error")
    for a in (a1, a2):
        a.grid(True, which="both", alpha=0.3)
        if a.get_legend_handles_labels()[0]:
            a.legend(loc="best")
    return _save(fig, out_dir, "state_error", runs)


def plot_paths(runs, out_dir):
    n = min(len(runs), 4)
    fig, axes = _fig(runs, 1, n, figsize=(5.5 * n, 5.2), squeeze=False)
    for ax, ra in zip(axes[0], runs):
        for i, (u, tr) in enumerate(sorted(ra.paths.items())):
            a = tr.array()
            if not len(a):
                continue
            c = f"C{i % 10}"
            ax.plot(a[:, 0], a[:, 1], color=c, lw=1.0)
            ax.plot(a[:, 2], a[:, 3], color=c, lw=0.8, ls="--", alpha=0.6)
            ax.plot(a[0, 0], a[0, 1], "o", color=c, ms=3)
            ax.plot(a[-1, 2], a[-1, 3], "x", color=c, ms=6)
        ax.plot([], [], "k-", label="path")
        ax.plot([], [], "k--", label="reference")
        ax.plot([], [], "ko", ms=3, label="start")
        ax.plot([], [], "kx", label="reference at the end")
        if ra.sc is not None:
            bs, obj = ra.sc.channel.bs_position, ra.sc.radar.object_position
            ax.plot(bs[0], bs[1], "^", color="0.2", ms=8, label="BS")
            ax.plot(obj[0], obj[1], "*", color="red", ms=10, label="sensed object")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title("Paths and references (top view)" + (f": {ra.label}" if len(runs) > 1 else ""))
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=7)
    return _save(fig, out_dir, "paths", runs)


def plot_accel(runs, out_dir):
    """Commanded |u| (what the BS asked, before the agent's clipping) vs achieved |dv/dt| of the vehicles,
    swarm mean with the min-max band: where they part, the vehicle cannot follow (limits, lag)."""
    have = [ra for ra in runs if len(ra.acc_cmd) or len(ra.accel)]
    if not have:
        return None
    fig, ax = _fig(runs, figsize=(8, 4))
    for i, ra in enumerate(have):
        cmd = ra.acc_cmd if len(ra.acc_cmd) else ra.accel
        k, mean, lo, hi = cmd.gapped()
        _band(ax, ra.t(k), mean, lo, hi, _lab(ra, runs, "commanded |u|"), color=f"C{2 * i}")
        if len(ra.acc_ach):
            k, mean, lo, hi = ra.acc_ach.gapped()
            _band(ax, ra.t(k), mean, lo, hi, _lab(ra, runs, "achieved |dv/dt|"), color=f"C{2 * i + 1}", ls="--")
    ax.set_yscale("symlog", linthresh=0.01)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("acceleration (m/s²)")
    ax.set_title("Commanded vs achieved acceleration")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="best")
    return _save(fig, out_dir, "accel", runs)


def plot_sensing(runs, out_dir):
    fig, (a1, a2) = _fig(runs, 2, 1, figsize=(8, 5.5), sharex=True)
    deg = np.degrees
    for i, ra in enumerate(runs):
        for s, name, ls in ((ra.alpha_ul, "uplink", "-"), (ra.alpha_dl, "downlink", "--")):
            k, mean, lo, hi = s.gapped()
            if len(k):
                c = f"C{2 * i + (name == 'downlink')}"
                _band(a1, ra.t(k), deg(mean), deg(lo), deg(hi), _lab(ra, runs, name), color=c, ls=ls)
                if ra.alpha_true is not None:
                    a2.semilogy(ra.t(k), np.maximum(deg(np.abs(mean - ra.alpha_true)), 1e-9), lw=1, color=c, ls=ls,
                                label=_lab(ra, runs, name))
    if runs and runs[0].alpha_true is not None:
        a1.axhline(np.degrees(runs[0].alpha_true), color="k", ls=":", label="true")
    a1.set_ylabel("estimated angle α (deg)")
    a1.set_title("Sensing: MUSIC angle estimates and their error")
    a2.set_ylabel("|α̂ − α| (deg)")
    a2.set_xlabel("time (s)")
    for a in (a1, a2):
        a.grid(True, alpha=0.3)
        if a.get_legend_handles_labels()[0]:
            a.legend(loc="best")
    return _save(fig, out_dir, "sensing", runs)


def plot_spectra(runs, out_dir):
    panels = [(ra, wf, name) for ra in runs for wf, name in ((ra.wf_ul, "uplink"), (ra.wf_dl, "downlink"))
              if wf.rows]
    if not panels:
        return None
    n = min(len(panels), 4)
    fig, axes = _fig(runs, 1, n, figsize=(4.8 * n, 4.2), squeeze=False)
    for ax, (ra, wf, name) in zip(axes[0], panels):
        ks, img = wf.array()
        t = ra.t(ks)
        im = ax.imshow(img, aspect="auto", origin="lower", cmap="viridis",
                       extent=[np.degrees(wf.grid[0]), np.degrees(wf.grid[1]), t[0],
                               t[-1] if len(t) > 1 else t[0] + ra.dt])
        if ra.alpha_true is not None:
            ax.axvline(np.degrees(ra.alpha_true), color="w", ls=":", lw=1)
        ax.set_xlabel("angle (deg)")
        ax.set_ylabel("time (s)")
        ax.set_title(f"MUSIC {name} spectrum (dotted: true angle)" + (f": {ra.label}" if len(runs) > 1 else ""))
        fig.colorbar(im, ax=ax, label="pseudo-spectrum (dB)")
    return _save(fig, out_dir, "spectra", runs)


def plot_snr(runs, out_dir):
    have = [ra for ra in runs if len(ra.bs_snr) or len(ra.sense_snr)]
    if not have:
        return None
    fig, ax = _fig(runs, figsize=(8, 3.5))
    gammas = set()
    for i, ra in enumerate(have):
        s = ra.bs_snr if len(ra.bs_snr) else ra.sense_snr
        k, mean, lo, hi = s.gapped()
        what = "achieved"
        if ra.bs_skipped:
            what += f" (gaps: {ra.bs_skipped} skipped)"
        _band(ax, ra.t(k), mean, lo, hi, _lab(ra, runs, what), color=f"C{i}")
        if ra.gamma_snr_db is not None:
            gammas.add(ra.gamma_snr_db)
    for g in sorted(gammas):
        ax.axhline(g, ls=":", color="k", lw=1, label=f"γ_SNR = {g:g} dB")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("sensing SNR (dB)")
    ax.set_title("Sensing SNR at the BS")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    return _save(fig, out_dir, "snr", runs)


def _cum(series):
    k, mean, _, _ = series.arrays()
    if not len(k):
        return k, k
    # bucket mean * bucket count = bucket sum
    counts = np.array([series.b[i][1] for i in sorted(series.b)], float)
    return k, np.cumsum(mean * counts)


def plot_losses(runs, out_dir):
    fig, ax = _fig(runs, figsize=(8, 3.5))
    any_line = False
    for i, ra in enumerate(runs):
        for j, (s, name) in enumerate(((ra.bs_lost, "UL slots lost at the BS"),
                                       (ra.agent_lost_series, "DL samples lost at the UAVs"),
                                       (ra.bs_miss, "BS deadline misses"))):
            k, c = _cum(s)
            if len(k) and c[-1] > 0:
                ax.step(ra.t(k), c, where="post", color=f"C{j}", ls=("-", "--", ":", "-.")[i % 4],
                        label=_lab(ra, runs, name))
                any_line = True
    ax.set_xlabel("time (s)")
    ax.set_ylabel("cumulative count")
    ax.set_title("Lost slots and deadline misses")
    ax.grid(True, alpha=0.3)
    if any_line:
        ax.legend(loc="upper left")
    else:
        ax.text(0.5, 0.5, "no losses and no deadline misses", ha="center", va="center", transform=ax.transAxes)
    return _save(fig, out_dir, "losses", runs)


_STAGES = (("uplink", "UL decode"), ("sensing", "sensing"), ("downlink", "DL solve"), ("bs_period", "BS period"))


def plot_timing(runs, out_dir):
    """(a) the BS period time over the run (one line per run, dt dotted); (b) median and p99 of each
    stage per run; (c) transport latency per frame kind (first run)."""
    plt = _plt()
    fig = plt.figure(figsize=(12, 7.5), layout="constrained")
    gs = fig.add_gridspec(2, 2)
    a1 = fig.add_subplot(gs[0, :])
    a2, a3 = fig.add_subplot(gs[1, 0]), fig.add_subplot(gs[1, 1])
    dts = set()
    for i, ra in enumerate(runs):
        k, mean, lo, hi = ra.bs_series["bs_period"].gapped()
        if len(k):
            _band(a1, ra.t(k), mean, lo, hi, _lab(ra, runs, "BS period"), color=f"C{i}", lw=1)
        k, mean, _, _ = ra.agent_lat_series.gapped()
        if len(k):
            a1.plot(ra.t(k), mean, lw=0.8, ls="--", color=f"C{i}", alpha=0.7, label=_lab(ra, runs, "agents' period latency"))
        dts.add(ra.dt)
    for dt in sorted(dts):
        a1.axhline(1e3 * dt, color="k", ls=":", lw=1, label=f"dt = {1e3 * dt:g} ms")
    a1.set_xlabel("time (s)")
    a1.set_ylabel("time (ms)")
    a1.set_title("BS period time over the run")
    a1.grid(True, alpha=0.3)
    a1.legend(loc="upper right", ncols=2)
    # stage medians (bar) and p99 (whisker), grouped by stage, one colour per run
    stages = list(_STAGES) + [("agents", "agents' period")]
    width = 0.8 / max(1, len(runs))
    for i, ra in enumerate(runs):
        med, p99 = [], []
        for key, _ in stages:
            st = ra.agent_lat_s.stats() if key == "agents" else (ra.bs_t[key].stats() if ra.bs_t[key].n else None)
            med.append(st["median"] if st else np.nan)
            p99.append(st["p99"] if st else np.nan)
        x = np.arange(len(stages)) + (i - (len(runs) - 1) / 2) * width
        med, p99 = np.array(med), np.array(p99)
        a2.bar(x, med, width * 0.9, color=f"C{i}", label=_lab(ra, runs, "median (bar), p99 (line)"))
        a2.errorbar(x, med, yerr=[np.zeros_like(med), np.nan_to_num(p99 - med)], fmt="none", ecolor="k",
                    elinewidth=1, capsize=3)
    a2.set_xticks(np.arange(len(stages)), [lab for _, lab in stages])
    a2.set_ylabel("time (ms)")
    a2.set_yscale("log")
    a2.set_title("Per-stage time: median and p99")
    a2.grid(True, axis="y", which="both", alpha=0.3)
    a2.legend(loc="upper left")
    ra = runs[0]
    names = [k for k, v in sorted(ra.latency.items()) if v.n]
    if names:
        st = [ra.latency[k].stats() for k in names]
        x = np.arange(len(names))
        a3.bar(x - 0.2, [s["median"] for s in st], 0.4, label="median")
        a3.bar(x + 0.2, [s["p99"] for s in st], 0.4, label="p99")
        a3.set_xticks(x, [n.lower().replace("_", " ") for n in names], rotation=35, ha="right")
        a3.set_ylabel("receive − send time (ms)")
        a3.set_yscale("log")
        a3.set_title("Frame latency to the recorder" + (f": {ra.label}" if len(runs) > 1 else ""))
        a3.legend(loc="upper left")
        a3.grid(True, axis="y", which="both", alpha=0.3)
    return _save(fig, out_dir, "timing", runs)


_ROWS = (("periods", "periods"), ("uavs", "UAVs"), ("antennas", "antennas"), ("controller", "controller"),
         ("mean_abs_state_error", "mean |x - x_ref|"), ("final_state_error", "final |x - x_ref|"),
         ("sensing_error_ul_rad", "UL sensing error (rad)"), ("sensing_error_dl_rad", "DL sensing error (rad)"),
         ("bs_skipped_periods", "BS periods skipped"),
         ("min_sensing_snr_db", "min sensing SNR (dB)"), ("lost_slots", "lost UL slots"),
         ("dl_lost_samples", "lost DL samples"), ("deadline_misses", "deadline misses"),
         ("period_latency_ms_p50", "period latency p50 (ms)"), ("period_latency_ms_p99", "period latency p99 (ms)"))


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.6g}"
    return html.escape(str(v)) if v is not None else "-"


_TITLES = {"state_error": "State error", "paths": "Paths", "accel": "Acceleration", "sensing": "Sensing",
           "spectra": "MUSIC spectra", "snr": "Sensing SNR", "losses": "Losses", "timing": "Timing"}


def write_report(runs, summaries, out_dir: str) -> str:
    """All plots (PNG) and report.html (images inlined) in out_dir; returns the HTML path."""
    images = []
    for name in PLOTS:
        fn = globals()[f"plot_{name}"]
        try:
            p = fn(runs, out_dir)
        except Exception as exc:  # one bad plot must not cost the report
            images.append((name, None, f"plot failed: {exc}"))
            continue
        if p:
            images.append((name, p, ""))
    head = "".join(f"<th>{html.escape(s['label'])}</th>" for s in summaries)
    table = [dict(s, bs_skipped_periods=s.get("bs", {}).get("skipped_periods")) for s in summaries]
    scen_keys = [k for k, _ in runs[0].scenario_rows()] if runs else []
    scen = [dict(ra.scenario_rows()) for ra in runs]
    scenario = "".join(f"<tr><td>{html.escape(k)}</td>" + "".join(f"<td>{html.escape(d.get(k, '-'))}</td>" for d in scen)
                       + "</tr>" for k in scen_keys)
    rows = "".join(f"<tr><td>{lab}</td>" + "".join(f"<td>{_fmt(s.get(key))}</td>" for s in table) + "</tr>"
                   for key, lab in _ROWS)
    timing = "".join(f"<tr><td>BS {html.escape(k)} median (ms)</td>" +
                     "".join(f"<td>{_fmt(s['timings_ms'].get(k))}</td>" for s in summaries) + "</tr>"
                     for k in ("uplink", "sensing", "downlink", "bs_period"))
    warn = ""
    for s in summaries:
        i = s["integrity"]
        if not i["complete"] or i["corrupt_chunks"] or i["error"]:
            warn += (f"<p class='warn'>{html.escape(s['log'])}: damaged or truncated at byte offset "
                     f"{i['error_offset']}: {html.escape(str(i['error']))}; analysed the {i['messages_read']} "
                     f"readable messages.</p>")
        for w in s["logs"]["warnings"][:20]:
            warn += (f"<p class='log'>[{html.escape(s['label'])}] period {w['period']} {html.escape(w['sender'])} "
                     f"level {w['level']}: {html.escape(w['message'])}</p>")
    figs = ""
    for name, path, err in images:
        if path is None:
            figs += f"<h2>{name}</h2><p class='warn'>{html.escape(err)}</p>"
            continue
        with open(path, "rb") as fh:
            b64 = base64.b64encode(fh.read()).decode()
        figs += f"<h2>{_TITLES.get(name, name)}</h2><img src='data:image/png;base64,{b64}' alt='{name}'>"
    doc = summaries[0] if len(summaries) == 1 else {"runs": summaries}
    js = html.escape(json.dumps(doc, indent=1, default=str))
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>ISAC-OTA run analysis</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1400px}} table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:3px 8px;text-align:right}} td:first-child{{text-align:left}}
img{{max-width:100%}} .warn{{color:#a00}} .log{{color:#666;font-family:monospace;margin:0}}</style></head><body>
<h1>ISAC-OTA run analysis</h1>
<h2>Scenario</h2>
<table><tr><th></th>{head}</tr>{scenario}</table>
<h2>Results</h2>
<table><tr><th></th>{head}</tr>{rows}{timing}</table>
{warn}
{figs}
<h2>summary.json</h2><details><summary>show</summary><pre>{js}</pre></details>
</body></html>"""
    path = os.path.join(out_dir, "report.html")
    with open(path, "w") as fh:
        fh.write(page)
    return path
