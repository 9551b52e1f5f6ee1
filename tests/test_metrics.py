"""Training metrics: the JSON-lines file, its truncation on resume, the curves, TensorBoard."""

from __future__ import annotations

import struct

from jaxkart import metrics


def read_events(log_dir):
    """(tag, step, value) of every scalar in a TensorBoard log directory (TFRecord framing)."""
    from tensorboardX.proto import event_pb2

    out = []
    for path in sorted(log_dir.iterdir()):
        data = path.read_bytes()
        i = 0
        while i < len(data):
            (length,) = struct.unpack_from("<Q", data, i)
            record = data[i + 12:i + 12 + length]
            i += 12 + length + 4
            event = event_pb2.Event.FromString(record)
            for value in event.summary.value:
                out.append((value.tag, event.step, round(value.simple_value, 6)))
    return out


def test_writer_truncates_on_resume_and_tensorboard_follows(tmp_path):
    writer = metrics.MetricsWriter(tmp_path / "metrics.jsonl")
    for step in (10, 20, 30):
        writer.write(step, {"train/loss": 1.0 / step, "val/loss": float("nan")})
    with open(writer.path, "a") as f:
        f.write('{"step": 40, "train/lo')  # a killed run's partial last line
    records = metrics.read_metrics(writer.path)
    assert [r["step"] for r in records] == [10, 20, 30] and records[0]["val/loss"] is None
    log_dir = tmp_path / "tensorboard"
    metrics.write_tensorboard(writer.path, log_dir)
    assert read_events(log_dir) == [("train/loss", s, round(1.0 / s, 6)) for s in (10, 20, 30)]
    writer.truncate_after(20)  # resumed from step 20: later records go, and so do their events
    writer.write(30, {"train/loss": 0.5})
    metrics.write_tensorboard(writer.path, log_dir)
    assert read_events(log_dir) == [("train/loss", 10, 0.1), ("train/loss", 20, 0.05),
                                    ("train/loss", 30, 0.5)]
    png = metrics.plot_learning_curves(writer.path, tmp_path / "curves.png")
    assert png.read_bytes()[:4] == b"\x89PNG"
