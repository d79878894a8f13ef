"""``isac-ota analyze LOG --foxglove OUT.mcap``: a copy of a log with the Foxglove channels of
``isac_ota.mcaplog.foxglove`` added (the channels are listed there).  A log that already has them
(``isac-ota run`` records them) gets them derived afresh, once: the old ones are not copied."""
from __future__ import annotations

from isac_ota.mcaplog.foxglove import TOPICS, FoxgloveDeriver, FoxgloveWriter


def _derived(ch) -> bool:
    return ch.metadata.get("derived") == "foxglove" or ch.topic in TOPICS


def convert(src: str, dst: str, *, skip_corrupt: bool = False) -> int:
    """Copy ``src`` to ``dst`` (same schemas, channels, messages, metadata) adding the Foxglove channels;
    returns the number of Foxglove messages written.  Streaming (bounded memory)."""
    from mcap.writer import CompressionType, Writer

    from isac_ota.mcaplog.read import LogReader

    from .logmeta import read_run_config

    cfg, _ = read_run_config(src)
    reader = LogReader(src, skip_corrupt=skip_corrupt)
    fh = open(dst, "wb")
    w = Writer(fh, compression=CompressionType.ZSTD)
    w.start(profile="", library="isac-ota foxglove convert")
    fw = FoxgloveWriter(w)
    der = FoxgloveDeriver(cfg)
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    meta_done: set = set()
    for m in reader:
        for name, md in reader.metadata.items():
            if name not in meta_done:
                w.add_metadata(name, md)
                meta_done.add(name)
        ch = reader.channels[m.channel_id]
        if _derived(ch):   # derived again below, from the frames
            continue
        cid = channels.get(m.channel_id)
        if cid is None:
            sc = reader.schemas.get(ch.schema_id)
            sid = 0
            if sc is not None:
                sid = schemas.get(sc.id)
                if sid is None:
                    sid = schemas[sc.id] = w.register_schema(name=sc.name, encoding=sc.encoding, data=sc.data)
            cid = channels[m.channel_id] = w.register_channel(topic=ch.topic, message_encoding=ch.message_encoding,
                                                              schema_id=sid, metadata=dict(ch.metadata))
        w.add_message(channel_id=cid, log_time=m.log_time_ns, publish_time=m.publish_time_ns, data=m.data,
                      sequence=m.sequence)
        if m.frame is not None:
            fw.write(der.on_frame(m.frame, m.log_time_ns))
    fw.write(der.flush())
    for name, md in reader.metadata.items():
        if name not in meta_done:
            w.add_metadata(name, md)
    w.finish()
    fh.close()
    return fw.messages


# -- the layout shipped as docs/foxglove-layout.json ---------------------------------------------

LAYOUT_FILE = "docs/foxglove-layout.json"


def layout():
    """The Foxglove layout for a run (a log with the derived channels, or ``--foxglove-live``): the 3D
    swarm (UAV spheres, reference cubes, BS, sensed object) beside plots of position error,
    acceleration, sensing angle and SNR per UAV / period, and the processes' log.  Built with the
    official ``foxglove.layouts`` types; every topic and field it names is in a default run's log
    (``tests/test_foxglove_layout.py`` checks).  Regenerate: ``python -m isac_ota.analysis.foxglove``."""
    import foxglove.layouts as fl

    def plot(title, ylabel, series, legend=True):
        return fl.PlotPanel(title=title, config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=v, label=lab, enabled=True, timestamp_method="receiveTime",
                                 **({"array_expansion": "byIndex"} if "[:]" in v else {})) for v, lab in series],
            y_axis_label=ylabel, x_axis_label="time (receive time, s)", show_legend=legend,
            legend_display="top", show_x_axis_labels=True, show_y_axis_labels=True))

    three_d = fl.ThreeDeePanel(title="swarm (UAV spheres, reference cubes, BS grey, object red)", config=fl.ThreeDeeConfig(
        follow_tf="swarm", follow_mode="follow-none",
        camera_state=fl.ThreeDeeCameraState(distance=160.0, perspective=True, phi=55.0, theta_offset=45.0,
                                            target=(50.0, 50.0, 5.0), fovy=45.0, near=0.5, far=5000.0),
        topics={"/foxglove/swarm": fl.BaseRendererSceneUpdateTopicSettings(visible=True)}))
    plots = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(content=plot("position error per UAV", "|p - p_ref| (m)", [
            ("/foxglove/metrics.uav[:].pos_error_m", "UAV"), ("/foxglove/metrics.mean_pos_error_m", "mean")])),
        fl.SplitItem(content=plot("acceleration per UAV", "|u| (m/s²)", [
            ("/foxglove/metrics.uav[:].accel_mps2", "UAV")])),
        fl.SplitItem(content=plot("sensing angle", "alpha (deg)", [
            ("/foxglove/sensing.alpha_ul_deg", "uplink"), ("/foxglove/sensing.alpha_dl_deg", "downlink"),
            ("/foxglove/sensing.alpha_true_deg", "true")])),
        fl.SplitItem(content=plot("sensing SNR at the BS", "SNR (dB)", [("/foxglove/bs.snr_db", "achieved")])),
    ])
    logs = fl.LogPanel(title="process logs", config=fl.LogConfig(topic_to_render="/foxglove/log", show_name=True))
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=fl.SplitContainer(direction="column", items=[
            fl.SplitItem(proportion=4, content=three_d), fl.SplitItem(proportion=1, content=logs)])),
        fl.SplitItem(proportion=2, content=plots)]))


def layout_json() -> str:
    import json

    return json.dumps(json.loads(layout().to_json()), indent=2, ensure_ascii=False) + "\n"


if __name__ == "__main__":
    import sys

    sys.stdout.write(layout_json())
