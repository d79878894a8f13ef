"""PNG plots and the self-contained HTML report of ``isac-ota analyze`` (one run or several overlaid)."""
from __future__ import annotations

import base64
import html
import json
import os

import numpy as np

PLOTS = ("state_error", "paths", "acceleration", "sensing", "spectra", "snr", "losses", "timing")


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save(fig, out_dir: str, name: str) -> str:
    path = os.path.join(out_dir, f"{name}.png")
    fig.savefig(path, dpi=100, bbox_inches="tight")
    _plt().close(fig)
    return path


def _band(ax, t, mean, lo, hi, label, color=None, step=False):
    line, = ax.plot(t, mean, label=label, color=color, lw=1.2)
    if len(t) and np.any(hi > lo):
        ax.fill_between(t, lo, hi, color=line.get_color(), alpha=0.15, lw=0)
    return line


def plot_state_error(runs, out_dir):
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 4.5))
    single = len(runs) == 1
    for ra in runs:
        if single:
            for n, s in sorted(ra.uav_err.items())[:50]:
                k, mean, _, _ = s.arrays()
                ax.plot(ra.t(k), mean, lw=0.5, alpha=0.35, color="grey")
        k, mean, lo, hi = ra.err_series.arrays()
        _band(ax, ra.t(k), mean, lo, hi, f"{ra.label} mean" if not single else "mean over UAVs",
              color="C0" if single else None)
    if single and runs[0].uav_err:
        ax.plot([], [], lw=0.5, color="grey", label="per UAV")
    ax.set_yscale("log")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("mean |x - x_ref|")
    ax.set_title("State error")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, out_dir, "state_error")


def plot_acceleration(runs, out_dir):
    """Commanded |u| (what the BS asked, before the agent's clipping) vs achieved |dv/dt| of the vehicles,
    swarm mean with the min-max band: where they part, the vehicle cannot follow (limits, lag)."""
    if not any(len(ra.acc_cmd) for ra in runs):
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 4.0))
    for i, ra in enumerate(runs):
        tag = "" if len(runs) == 1 else f"{ra.label} "
        for series, what, ls in ((ra.acc_cmd, "commanded |u|", "-"), (ra.acc_ach, "achieved |dv/dt|", "--")):
            k, mean, lo, hi = series.arrays()
            line = _band(ax, ra.t(k), mean, lo, hi, tag + what, color=f"C{2 * i + (ls == '--')}")
            line.set_linestyle(ls)
    ax.set_yscale("symlog", linthresh=0.01)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("acceleration (m/s^2)")
    ax.set_title("Commanded vs achieved acceleration")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, out_dir, "acceleration")


def plot_paths(runs, out_dir):
    plt = _plt()
    n = min(len(runs), 4)
    fig, axes = plt.subplots(1, n, figsize=(5.5 * n, 5), squeeze=False)
    for ax, ra in zip(axes[0], runs):
        for i, (u, tr) in enumerate(sorted(ra.paths.items())):
            a = tr.array()
            if not len(a):
                continue
            c = f"C{i % 10}"
            ax.plot(a[:, 0], a[:, 1], color=c, lw=1.0)
            ax.plot(a[:, 2], a[:, 3], color=c, lw=0.8, ls="--", alpha=0.6)
            ax.plot(a[0, 0], a[0, 1], "o", color=c, ms=3)
            ax.plot(a[-1, 0], a[-1, 1], "s", color=c, ms=3)
            ax.plot(a[-1, 2], a[-1, 3], "x", color=c, ms=6)
        ax.plot([], [], "k-", label="path")
        ax.plot([], [], "k--", label="reference")
        ax.plot([], [], "kx", label="reference at the end")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(f"Paths vs references: {ra.label}")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    return _save(fig, out_dir, "paths")


def plot_sensing(runs, out_dir):
    plt = _plt()
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for ra in runs:
        for s, name in ((ra.alpha_ul, "UL"), (ra.alpha_dl, "DL")):
            k, mean, lo, hi = s.arrays()
            if len(k):
                _band(a1, ra.t(k), mean, lo, hi, f"{ra.label} alpha {name}")
                if ra.alpha_true is not None:
                    a2.semilogy(ra.t(k), np.maximum(np.abs(mean - ra.alpha_true), 1e-12), lw=1,
                                label=f"{ra.label} |alpha {name} - alpha|")
    if runs and runs[0].alpha_true is not None:
        a1.axhline(runs[0].alpha_true, color="k", ls=":", label="true angle")
    a1.set_ylabel("angle (rad)")
    a1.set_title("Sensing estimates")
    a2.set_ylabel("sensing error (rad)")
    a2.set_xlabel("time (s)")
    for a in (a1, a2):
        a.grid(True, alpha=0.3)
        a.legend(fontsize=8)
    return _save(fig, out_dir, "sensing")


def plot_spectra(runs, out_dir):
    panels = [(ra, wf, name) for ra in runs for wf, name in ((ra.wf_ul, "uplink"), (ra.wf_dl, "downlink"))
              if wf.rows]
    if not panels:
        return None
    plt = _plt()
    n = min(len(panels), 4)
    fig, axes = plt.subplots(1, n, figsize=(5.5 * n, 4.5), squeeze=False)
    for ax, (ra, wf, name) in zip(axes[0], panels):
        ks, img = wf.array()
        t = ra.t(ks)
        im = ax.imshow(img, aspect="auto", origin="lower", cmap="viridis",
                       extent=[wf.grid[0], wf.grid[1], t[0], t[-1] if len(t) > 1 else t[0] + ra.dt])
        if ra.alpha_true is not None:
            ax.axvline(ra.alpha_true, color="w", ls=":", lw=1)
        ax.set_xlabel("angle (rad)")
        ax.set_ylabel("time (s)")
        ax.set_title(f"MUSIC {name} spectrum (dB): {ra.label}")
        fig.colorbar(im, ax=ax)
    return _save(fig, out_dir, "spectra")


def plot_snr(runs, out_dir):
    have = [ra for ra in runs if len(ra.bs_snr) or len(ra.sense_snr)]
    if not have:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 4))
    for ra in have:
        s = ra.bs_snr if len(ra.bs_snr) else ra.sense_snr
        k, mean, lo, hi = s.arrays()
        _band(ax, ra.t(k), mean, lo, hi, f"{ra.label} min sensing SNR")
        if ra.gamma_snr_db is not None:
            ax.axhline(ra.gamma_snr_db, ls=":", color="k", lw=1)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("SNR (dB)")
    ax.set_title("Achieved sensing SNR (dotted: gamma_SNR)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, out_dir, "snr")


def _cum(series):
    k, mean, _, _ = series.arrays()
    if not len(k):
        return k, k
    # bucket mean * bucket count = bucket sum
    counts = np.array([series.b[i][1] for i in sorted(series.b)], float)
    return k, np.cumsum(mean * counts)


def plot_losses(runs, out_dir):
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 4))
    any_line = False
    for ra in runs:
        for s, name in ((ra.bs_lost, "UL slots lost at BS"), (ra.agent_lost_series, "DL samples lost at UAVs"),
                        (ra.bs_miss, "BS deadline misses")):
            k, c = _cum(s)
            if len(k):
                ax.step(ra.t(k), c, where="post", label=f"{ra.label}: {name}")
                any_line = True
    ax.set_xlabel("time (s)")
    ax.set_ylabel("cumulative count")
    ax.set_title("Lost slots and deadline misses")
    ax.grid(True, alpha=0.3)
    if any_line:
        ax.legend(fontsize=8)
    return _save(fig, out_dir, "losses")


def plot_timing(runs, out_dir):
    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(13, 4.5))
    for ra in runs:
        for name, s in ra.bs_series.items():
            k, mean, _, _ = s.arrays()
            if len(k) and np.any(mean > 0):
                a1.plot(ra.t(k), mean, lw=1, label=f"{ra.label} BS {name}")
        k, mean, _, _ = ra.agent_lat_series.arrays()
        if len(k):
            a1.plot(ra.t(k), mean, lw=1, ls="--", label=f"{ra.label} agents period latency")
    a1.set_yscale("symlog", linthresh=0.01)
    a1.set_xlabel("time (s)")
    a1.set_ylabel("ms")
    a1.set_title("Per-process timing")
    a1.grid(True, alpha=0.3)
    a1.legend(fontsize=7)
    ra = runs[0]
    names = [k for k, v in sorted(ra.latency.items()) if v.n]
    if names:
        st = [ra.latency[k].stats() for k in names]
        x = np.arange(len(names))
        a2.bar(x - 0.2, [s["median"] for s in st], 0.4, label="median")
        a2.bar(x + 0.2, [s["p99"] for s in st], 0.4, label="p99")
        a2.set_xticks(x, names, rotation=45, ha="right", fontsize=8)
        a2.set_ylabel("ms (receive - send time)")
        a2.set_title(f"Transport latency to the recorder: {ra.label}")
        a2.legend(fontsize=8)
        a2.grid(True, axis="y", alpha=0.3)
    return _save(fig, out_dir, "timing")


_ROWS = (("periods", "periods"), ("uavs", "UAVs"), ("antennas", "antennas"), ("controller", "controller"),
         ("mean_abs_state_error", "mean |x - x_ref|"), ("final_state_error", "final |x - x_ref|"),
         ("sensing_error_ul_rad", "UL sensing error (rad)"), ("sensing_error_dl_rad", "DL sensing error (rad)"),
         ("min_sensing_snr_db", "min sensing SNR (dB)"), ("lost_slots", "lost UL slots"),
         ("dl_lost_samples", "lost DL samples"), ("deadline_misses", "deadline misses"),
         ("period_latency_ms_p50", "period latency p50 (ms)"), ("period_latency_ms_p99", "period latency p99 (ms)"))


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.6g}"
    return html.escape(str(v)) if v is not None else "-"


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
    rows = "".join(f"<tr><td>{lab}</td>" + "".join(f"<td>{_fmt(s.get(key))}</td>" for s in summaries) + "</tr>"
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
        figs += f"<h2>{name.replace('_', ' ')}</h2><img src='data:image/png;base64,{b64}' alt='{name}'>"
    doc = summaries[0] if len(summaries) == 1 else {"runs": summaries}
    js = html.escape(json.dumps(doc, indent=1, default=str))
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>ISAC-OTA run analysis</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1400px}} table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:3px 8px;text-align:right}} td:first-child{{text-align:left}}
img{{max-width:100%}} .warn{{color:#a00}} .log{{color:#666;font-family:monospace;margin:0}}</style></head><body>
<h1>ISAC-OTA run analysis</h1>
<table><tr><th></th>{head}</tr>{rows}{timing}</table>
{warn}
{figs}
<h2>summary.json</h2><details><summary>show</summary><pre>{js}</pre></details>
</body></html>"""
    path = os.path.join(out_dir, "report.html")
    with open(path, "w") as fh:
        fh.write(page)
    return path
