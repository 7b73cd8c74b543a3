"""What `valve replay --out DIR` writes for each log: an MCAP of the log with the recomputed messages beside its own
topics, and a figure of the commanded and the recomputed correction rate.

- `<stem>.replay.mcap`: every record of the original (its schemas, channels, messages in file order, metadata),
  plus the replay's /robot/joint_command, /controller/state and /loop/timing under record.REPLAY_PREFIX (the same
  schemas), each at the log time of the tick it was computed in, so Foxglove plots the two side by side; and a
  "replay" metadata record (record.META_REPLAY) saying how they were made. Written as .part and renamed.
- `<stem>.replay.png`: the correction rate |ż_G| the log's controller commanded and the replay's, and the
  largest joint-speed difference per tick, against the trial's time.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import orjson
from mcap.writer import CompressionType, Writer

from protocols import record
from runner import __version__
from runner.replay.compare import COMPARED_TOPICS, ReplayReport

_OPTIONS = orjson.OPT_SERIALIZE_NUMPY


def output_paths(out_dir: Path, stem: str) -> tuple[Path, Path]:
    return out_dir / f"{stem}.replay.mcap", out_dir / f"{stem}.replay.png"


def write_outputs(report: ReplayReport, out_dir: Path) -> tuple[Path, Path]:
    """Both files for one replayed log; refuses to overwrite either."""
    rec = report.recorded
    assert rec is not None and report.recorder is not None
    mcap_path, png_path = output_paths(out_dir, rec.stem)
    for p in (mcap_path, png_path):
        if p.exists():
            raise FileExistsError(f"{p} already exists; not overwriting it (choose another --out)")
    out_dir.mkdir(parents=True, exist_ok=True)
    write_mcap(report, mcap_path)
    plot_correction_rate(report, png_path)
    return mcap_path, png_path


def replay_metadata(report: ReplayReport) -> dict[str, str]:
    d = report.first_difference
    return {
        "mode": report.mode,
        "overrides": json.dumps(list(report.overrides)),
        "tolerance_rad_s": repr(report.tolerance_rad_s),
        "source": str(report.path),
        "software_version": __version__,
        "ticks_logged": str(report.ticks_logged),
        "ticks_compared": str(report.ticks_compared),
        "max_command_diff_rad_s": repr(report.max_command_diff_rad_s),
        "first_difference": "" if d is None else d.describe(),
        "logged_ending": report.logged_ending,
        "replay_ending": report.replay_ending,
        "notes": json.dumps(report.notes),
    }


def write_mcap(report: ReplayReport, path: Path) -> Path:
    rec, recorder = report.recorded, report.recorder
    assert rec is not None and recorder is not None
    tmp = path.with_name(path.name + ".part")
    tick_time = {t.index: t.log_time_ns for t in rec.ticks}
    with open(tmp, "wb") as f:
        try:
            w = Writer(f, compression=CompressionType.LZ4)
            w.start(profile="", library=f"valve {__version__} replay")
            schema_ids = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in rec.schemas.items()}
            channel_ids = {}
            for cid, c in rec.channels.items():
                channel_ids[cid] = w.register_channel(c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0),
                                                      dict(c.metadata))  # fmt: skip
            replay_channels = {}
            for topic in COMPARED_TOPICS:
                t = record.TOPICS[topic]
                schema = w.register_schema(t.schema_name, record.SCHEMA_ENCODING, orjson.dumps(t.json_schema()))
                replay_channels[topic] = w.register_channel(record.REPLAY_PREFIX + topic, record.MESSAGE_ENCODING,
                                                            schema, {"replay_mode": report.mode})  # fmt: skip
            for m in rec.messages:
                w.add_message(channel_ids[m.channel_id], m.log_time_ns, bytes(m.data), m.log_time_ns, m.sequence)
            for topic, by_tick in recorder.by_tick.items():
                for seq, (k, msg) in enumerate(sorted(by_tick.items()), start=1):
                    t_ns = tick_time[k]
                    w.add_message(replay_channels[topic], t_ns, orjson.dumps(msg, option=_OPTIONS), t_ns, seq)
            for name, meta in rec.metadata.items():
                w.add_metadata(name, meta)
            w.add_metadata(record.META_REPLAY, replay_metadata(report))
            w.finish()
            f.flush()
            os.fsync(f.fileno())
        except BaseException:
            f.close()
            tmp.unlink(missing_ok=True)
            raise
    os.replace(tmp, path)
    return path


def plot_correction_rate(report: ReplayReport, path: Path) -> Path:
    """Commanded and recomputed |ż_G| (°/s), and max_j |Δq̇_j| per tick, against t."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rec, recorder = report.recorded, report.recorder
    assert rec is not None and recorder is not None
    cs = record.CONTROLLER_STATE
    logged = [(t.outputs[cs]["t_s"], t.outputs[cs]["correction_rate_rad_s"]) for t in rec.ticks if cs in t.outputs]
    redone = [(m["t_s"], m["correction_rate_rad_s"]) for _, m in sorted(recorder.by_tick[cs].items())]
    jc = record.JOINT_COMMAND
    both = [(t.outputs[jc]["t_s"], t.outputs[jc]["qd_rad_s"], recorder.by_tick[jc][t.index]["qd_rad_s"])
            for t in rec.ticks if jc in t.outputs and t.index in recorder.by_tick[jc]]  # fmt: skip
    fig = Figure(figsize=(8.0, 5.2), layout="constrained")
    FigureCanvasAgg(fig)
    top, bottom = fig.subplots(2, 1, sharex=True, height_ratios=(2, 1))
    if logged:
        t, v = np.array(logged, dtype=float).T
        top.plot(t, np.degrees(v), color="0.25", lw=2.2, label="commanded (the log)")
    if redone:
        t, v = np.array(redone, dtype=float).T
        top.plot(t, np.degrees(v), color="tab:orange", lw=1.0, ls="--", label="recomputed (today's code)")
    top.set_ylabel("correction rate |ż_G|, °/s")
    top.legend(loc="upper right", fontsize=8)
    if both:
        t = np.array([b[0] for b in both], dtype=float)
        gap = np.max(np.abs(np.array([b[1] for b in both], float) - np.array([b[2] for b in both], float)), axis=1)
        bottom.plot(t, gap, color="tab:red", lw=1.0)
    bottom.axhline(report.tolerance_rad_s, color="0.5", lw=0.8, ls=":", label=f"tolerance {report.tolerance_rad_s:g}")
    bottom.set_ylabel("max |Δq̇|, rad/s")
    bottom.set_xlabel("t, s (the trial's clock)")
    bottom.legend(loc="upper right", fontsize=8)
    what = ("WHAT-IF, open loop on the logged measurements: " + ", ".join(report.overrides)
            if report.overrides else "REGRESSION CHECK: today's code on the logged inputs")  # fmt: skip
    largest = report.max_command_diff_rad_s
    fig.suptitle(f"{rec.stem}: {what}\nlargest |Δq̇| {largest:.3g} rad/s over {report.commands_compared} commands"
                 + ("" if math.isfinite(largest) else " (a command is missing on one side)"), fontsize=9)  # fmt: skip
    tmp = path.with_name(path.name + ".part.png")
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)
    return path
