"""Grid folders for the grid's tests (tests/test_grid.py, test_grid_live.py, test_faults.py): a
run's progress.csv rows, a one-run grid that has written epoch 0, and what a grid.rrd holds."""

from __future__ import annotations

from pathlib import Path

ENV = "HopperBulletEnv-v0"
"""The env every grid test trains: a Bullet robot with a probe, quick to step."""
TINY = ["--steps-per-epoch", "200", "--num-envs", "1"]
"""``ppg-viz grid`` flags of a run that trains an epoch in about a second."""
HEADER = "Epoch,AverageEpRet,TotalEnvInteracts,Entropy,KL\n"


def progress_row(epoch: int) -> str:
    return f"{epoch},{10.0 * epoch},{200 * (epoch + 1)},{1.0 - 0.1 * epoch},{0.01 * epoch}\n"


def grid_rrd_contents(path: Path) -> dict[str, list[dict]]:
    """Every entity's rows in a grid.rrd: timelines, and the scalar, point count, class ids or text of each row."""
    from rerun.chunk import RrdReader

    rows: dict[str, list[dict]] = {}
    for chunk in RrdReader(str(path)).stream():
        batch = chunk.to_record_batch()
        names = set(batch.schema.names)
        columns = {name: batch.column(name).to_pylist() for name in names if name in ("epoch", "env_steps")}
        for row in range(batch.num_rows):
            entry: dict = {name: values[row] for name, values in columns.items()}
            if "Scalars:scalars" in names:
                value = batch.column("Scalars:scalars").to_pylist()[row]
                if not value:
                    continue
                entry["value"] = value[0]
            if "Points2D:positions" in names:
                entry["points"] = len(batch.column("Points2D:positions").to_pylist()[row] or [])
                if "Points2D:labels" in names:
                    entry["label"] = (batch.column("Points2D:labels").to_pylist()[row] or [""])[0]
                if "Points2D:class_ids" in names:
                    entry["class_ids"] = set(batch.column("Points2D:class_ids").to_pylist()[row] or [])
            for text in ("TextLog:text", "TextDocument:text"):
                if text in names:
                    entry["text"] = (batch.column(text).to_pylist()[row] or [""])[0]
            rows.setdefault(chunk.entity_path.lstrip("/"), []).append(entry)
    return rows


def one_running_run(tmp_path: Path):  # type: ignore[no-untyped-def]
    """A one-run grid folder whose run has written epoch 0: (grid_dir, spec, key, progress.csv, manifest)."""
    from ppg_core.config import TrainConfig
    from ppg_viz.experiments.manifest import GridSpec, Manifest, shared_train_fields

    grid_dir = tmp_path / "grid"
    spec = GridSpec((ENV,), ("ppo",), (1,), shared_train_fields(TrainConfig()))
    (key,) = spec.run_keys()
    key.run_dir(grid_dir).mkdir(parents=True)
    progress = key.run_dir(grid_dir) / "progress.csv"
    progress.write_text(HEADER + progress_row(0))
    manifest = Manifest.new(spec)
    manifest.runs[key.name].state = "running"
    return grid_dir, spec, key, progress, manifest
