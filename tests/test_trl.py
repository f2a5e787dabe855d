"""ppg_viz.trl: TRL's GRPOTrainer and RLOOTrainer in the plane, hub-free on CPU.

A tiny Qwen2 built from a config, an 11-word tokenizer built with ``tokenizers``, a toy reward
(the number of "a" tokens) and a 16-prompt in-memory dataset: a training run takes a second or
two on one core. Heavier cases (the other loss types, gradient accumulation) are ``-m slow``.
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("trl")

import torch
from trl import GRPOTrainer

from ppg_core.plane import PointClass
from ppg_viz import trl as plane_trl
from ppg_viz.trl import toy

from .conftest import rrd_rows

NUM_GENERATIONS = toy.NUM_GENERATIONS
count_a = toy.count_a


def make_trainer(tmp_path: Path, kind: str = "grpo", *, cls: type | None = None, **overrides: Any) -> Any:
    """A tiny trainer on :mod:`ppg_viz.trl.toy`'s task; ``overrides`` go to GRPOConfig / RLOOConfig."""
    return toy.trainer(tmp_path / "trainer", kind=kind, trainer_class=cls, **overrides)


def watched_run(tmp_path: Path, kind: str = "grpo", **overrides: Any) -> tuple[Any, list[plane_trl.TokenSnapshot]]:
    trainer = make_trainer(tmp_path, kind, **overrides)
    snapshots: list[plane_trl.TokenSnapshot] = []
    hook = plane_trl.watch(trainer, tmp_path / "run", sink=snapshots.append)
    assert hook is not None and hook.active
    trainer.train()
    assert not hook.active and not set(vars(trainer)) & set(plane_trl._METHODS), "unwrapped when training ends"
    return trainer, snapshots


def ppg_lines(captured: str) -> list[str]:
    return [line for line in captured.splitlines() if line.startswith("ppg-viz:")]


def logged_by_step(trainer: Any) -> dict[int, dict[str, float]]:
    return {
        entry["step"]: entry
        for entry in trainer.state.log_history
        if "clip_ratio/low_mean" in entry or "cispo_clip_ratio" in entry
    }


@pytest.fixture(scope="module")
def dapo_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Any, list[plane_trl.TokenSnapshot]]:
    """GRPOTrainer's default loss (dapo), 3 iterations per generation batch: clips both ways."""
    return watched_run(tmp_path_factory.mktemp("dapo"))


# ---- the pure rule ---------------------------------------------------------------------------------


def test_rule_by_hand() -> None:
    """TRL's rule on four hand-made tokens: clipped Q1 and Q3, delta's Q2, an unclipped Q4."""
    rule = plane_trl.TrlClipRule(loss_type="grpo", epsilon_low=0.2, epsilon_high=0.28, delta=1.5)
    advantages = torch.tensor([[1.0], [-1.0], [-1.0], [1.0]])
    d = torch.log(torch.tensor([[1.3], [0.7], [1.6], [0.9]]))
    flags = plane_trl.clip_flags(advantages, d, rule)
    classes = plane_trl.point_classes(advantages, d, flags).reshape(-1).tolist()
    assert classes == [PointClass.Q1_CLIPPED, PointClass.Q3_CLIPPED, PointClass.Q2_CLIPPED, PointClass.Q4]
    assert flags.two_sided.reshape(-1).tolist() == [False, False, True, False]
    mask = torch.ones(4, 1)
    stats = plane_trl.trl_masked_means(flags, mask).tolist()
    assert stats[:5] == [4, 1, 1, 2, 1] and stats[5:] == [0.25, 0.25, 0.5]
    assert rule.upper_line == pytest.approx(np.log(1.28)) and rule.lower_line == pytest.approx(np.log(0.8))
    assert plane_trl.TrlClipRule("sapo", 0.2, 0.2).metric_names == ()


# ---- the points are the loss's own -----------------------------------------------------------------


def assert_counts_equal_trl(trainer: Any, snapshots: list[plane_trl.TokenSnapshot]) -> None:
    """Each snapshot's counts equal TRL's own values of the same call, and TRL's log of the same step."""
    logged = logged_by_step(trainer)
    assert len(snapshots) == trainer.args.max_steps and sorted(logged) == [s.step for s in snapshots]
    for snapshot in snapshots:
        mine = snapshot.counts.as_trl_metrics()
        assert mine and set(mine) == set(snapshot.trl_logged)
        for name, value in mine.items():
            assert abs(value - snapshot.trl_logged[name]) <= 1e-6, (snapshot.step, name)
            assert abs(value - logged[snapshot.step][name]) <= 1e-6, (snapshot.step, name)
        classes = snapshot.class_ids
        assert not snapshot.subsampled
        assert np.count_nonzero(classes == PointClass.Q1_CLIPPED) == snapshot.counts.high
        assert np.count_nonzero(classes == PointClass.Q3_CLIPPED) == snapshot.counts.low
        assert sum(snapshot.class_points.values()) == snapshot.total_points == snapshot.counts.points
    assert sum(s.counts.low for s in snapshots) > 0 and sum(s.counts.high for s in snapshots) > 0, "clips both ways"


def test_dapo_counts_equal_trl_log(dapo_run: tuple[Any, list[plane_trl.TokenSnapshot]]) -> None:
    trainer, snapshots = dapo_run
    assert snapshots[0].rule.loss_type == "dapo" and snapshots[0].level == "token"
    assert_counts_equal_trl(trainer, snapshots)
    assert [s.iteration for s in snapshots] == [0, 1, 2, 0, 1, 2]
    assert not any(s.on_policy for s in snapshots)


def test_delta_counts_equal_trl_log(tmp_path: Path) -> None:
    trainer, snapshots = watched_run(tmp_path, loss_type="grpo", delta=1.25)
    assert_counts_equal_trl(trainer, snapshots)
    two_sided = sum(s.counts.two_sided for s in snapshots)
    assert two_sided > 0 and two_sided == sum(int(s.two_sided_clipped.sum()) for s in snapshots)
    for snapshot in snapshots:  # delta-clipped: A < 0, r > delta, drawn as Q2
        marked = snapshot.two_sided_clipped
        assert np.all(snapshot.advantages[marked] < 0) and np.all(snapshot.log_ratio[marked] > np.log(1.25))
        assert np.all(snapshot.class_ids[marked] == PointClass.Q2_CLIPPED)


def test_sequence_level_one_point_per_completion(tmp_path: Path) -> None:
    trainer, snapshots = watched_run(tmp_path, loss_type="grpo", importance_sampling_level="sequence")
    assert_counts_equal_trl(trainer, snapshots)
    for snapshot in snapshots:
        assert snapshot.level == "sequence" and snapshot.total_points == 8  # per_device_train_batch_size
        assert len(np.unique(snapshot.completion_index)) == 8 and np.all(snapshot.position_in_completion == -1)
        for text, reward, length in zip(snapshot.token_text, snapshot.reward, snapshot.completion_length, strict=True):
            words = text.split()
            assert set(words) <= set(toy.WORDS) and len(words) == length and reward == words.count("a")


def test_rloo_in_the_same_line(tmp_path: Path) -> None:
    trainer, snapshots = watched_run(tmp_path, "rloo", max_steps=3)
    assert snapshots[0].rule.loss_type == "rloo" and snapshots[0].level == "sequence"
    logged = logged_by_step(trainer)
    for snapshot in snapshots:
        for name, value in snapshot.counts.as_trl_metrics().items():
            assert abs(value - snapshot.trl_logged[name]) <= 1e-6 and abs(value - logged[snapshot.step][name]) <= 1e-6
    assert sum(s.counts.region for s in snapshots) > 0


# ---- a token is a token ----------------------------------------------------------------------------


def test_token_facts_follow_their_completion(dapo_run: tuple[Any, list[plane_trl.TokenSnapshot]]) -> None:
    """Through TRL's shuffle, each token keeps its completion's text, position, reward and group:
    the reward recounted from the tokens' texts, and GRPO's advantage recomputed from the rewards."""
    _, snapshots = dapo_run
    for snapshot in snapshots:
        assert set(snapshot.token_text) <= set(toy.WORDS)
        for completion in np.unique(snapshot.completion_index):
            mine = snapshot.completion_index == completion
            assert snapshot.position_in_completion[mine].tolist() == list(range(int(mine.sum())))
            assert np.all(snapshot.completion_length[mine] == mine.sum())
            words = snapshot.token_text[mine].tolist()
            assert snapshot.reward[mine][0] == words.count("a") and len(set(snapshot.reward[mine])) == 1
            assert len(set(snapshot.advantages[mine])) == 1
            assert np.all(snapshot.group_index[mine] == completion // NUM_GENERATIONS)
        for group in np.unique(snapshot.group_index):
            first = {}
            for completion, reward, advantage in zip(
                snapshot.completion_index, snapshot.reward, snapshot.advantages, strict=True
            ):
                if completion // NUM_GENERATIONS == group:
                    first.setdefault(int(completion), (float(reward), float(advantage)))
            if len(first) == NUM_GENERATIONS:  # every completion has a token under the mask
                rewards = torch.tensor([first[c][0] for c in sorted(first)])
                expected = (rewards - rewards.mean()) / (rewards.std() + 1e-4)
                assert np.allclose([first[c][1] for c in sorted(first)], expected.numpy(), atol=1e-5)
        assert snapshot.class_entropy and all(
            0 < value < np.log(len(toy.WORDS)) + 1e-4 for value in snapshot.class_entropy.values()
        )


# ---- training is untouched ----------------------------------------------------------------------


def test_bit_identical_weights_with_and_without(tmp_path: Path) -> None:
    def run(watched: bool) -> tuple[dict[str, torch.Tensor], torch.Tensor, list[float]]:
        trainer = make_trainer(tmp_path / str(watched), num_iterations=2, max_steps=4)
        if watched:
            assert plane_trl.watch(trainer, tmp_path / "run") is not None  # the whole recording, run.rrd too
        trainer.train()
        losses = [entry["loss"] for entry in trainer.state.log_history if "loss" in entry]
        return {k: v.detach().clone() for k, v in trainer.model.state_dict().items()}, torch.get_rng_state(), losses

    plain, watched = run(False), run(True)
    assert plain[0].keys() == watched[0].keys()
    assert all(torch.equal(plain[0][name], watched[0][name]) for name in plain[0])
    assert torch.equal(plain[1], watched[1]), "the hook drew from torch's RNG"
    assert plain[2] == watched[2]


# ---- the degenerate case is said ---------------------------------------------------------------------


def test_on_policy_is_said(tmp_path: Path) -> None:
    _, snapshots = watched_run(tmp_path, num_iterations=1, max_steps=3)
    for snapshot in snapshots:
        assert snapshot.on_policy and "on-policy" in snapshot.message and "num_iterations > 1" in snapshot.message
        assert np.all(snapshot.log_ratio == 0) and np.all(snapshot.class_ids == PointClass.AXIS)
        assert snapshot.counts.region == 0


def test_budget_is_an_even_subsample(tmp_path: Path) -> None:
    trainer = make_trainer(tmp_path, num_iterations=2, max_steps=2)
    snapshots: list[plane_trl.TokenSnapshot] = []
    plane_trl.watch(trainer, tmp_path / "run", max_points=5, sink=snapshots.append)
    trainer.train()
    for snapshot in snapshots:
        assert len(snapshot.advantages) == len(snapshot.token_text) == 5 < snapshot.total_points
        assert snapshot.subsampled and "even subsample" in snapshot.message
        assert snapshot.counts.points == snapshot.total_points == sum(snapshot.class_points.values())
        same = snapshot.completion_index[1:] == snapshot.completion_index[:-1]
        assert np.all(np.diff(snapshot.position_in_completion)[same] > 0), "row-major token order kept"


# ---- bad input: one line, and training goes on --------------------------------------------------------


def test_another_trainer_kind(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from transformers import Trainer, TrainingArguments

    trainer = Trainer(model=toy.model(), args=TrainingArguments(output_dir=str(tmp_path), use_cpu=True, report_to=[]))
    assert plane_trl.watch(trainer, tmp_path / "run") is None
    lines = ppg_lines(capsys.readouterr().err)
    assert len(lines) == 1 and "GRPOTrainer" in lines[0] and "training goes on" in lines[0]
    assert not set(vars(trainer)) & set(plane_trl._METHODS)


def test_liger_loss_flag(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    trainer = make_trainer(tmp_path, num_iterations=1, max_steps=1)
    trainer.args.use_liger_loss = True  # earlier TRLs' fused loss, which bypasses _compute_loss
    assert plane_trl.watch(trainer, tmp_path / "run") is None
    trainer.train()
    lines = ppg_lines(capsys.readouterr().err)
    assert len(lines) == 1 and "liger" in lines[0] and trainer.state.global_step == 1


class _Moved(GRPOTrainer):
    """A TRL where the loss moved: ``_compute_loss`` is gone, the loss is ``_policy_loss``."""

    _compute_loss = None  # type: ignore[assignment]
    _policy_loss = GRPOTrainer._compute_loss

    def compute_loss(
        self, model: Any, inputs: Any, return_outputs: bool = False, num_items_in_batch: Any = None
    ) -> Any:
        return self._policy_loss(model, inputs)


class _Resigned(GRPOTrainer):
    """A TRL whose ``_compute_loss`` takes other arguments."""

    def _compute_loss(self, inputs: Any, model: Any) -> Any:  # type: ignore[override]
        return GRPOTrainer._compute_loss(self, model, inputs)

    def compute_loss(
        self, model: Any, inputs: Any, return_outputs: bool = False, num_items_in_batch: Any = None
    ) -> Any:
        return self._compute_loss(inputs, model)


class _Bypass(GRPOTrainer):
    """A fused loss path: ``compute_loss`` never calls the instance's ``_compute_loss``."""

    def compute_loss(
        self, model: Any, inputs: Any, return_outputs: bool = False, num_items_in_batch: Any = None
    ) -> Any:
        return GRPOTrainer._compute_loss(self, model, inputs)


@pytest.mark.parametrize(("cls", "words"), [(_Moved, "no method _compute_loss"), (_Resigned, "is not _compute_loss")])
def test_moved_method(tmp_path: Path, capsys: pytest.CaptureFixture[str], cls: type, words: str) -> None:
    trainer = make_trainer(tmp_path, cls=cls, num_iterations=1, max_steps=1)
    assert plane_trl.watch(trainer, tmp_path / "run") is None
    trainer.train()
    lines = ppg_lines(capsys.readouterr().err)
    assert len(lines) == 1 and words in lines[0] and "training goes on" in lines[0]
    assert trainer.state.global_step == 1


def test_bypassed_loss_path(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    trainer = make_trainer(tmp_path, cls=_Bypass, num_iterations=1, max_steps=2)
    snapshots: list[plane_trl.TokenSnapshot] = []
    hook = plane_trl.watch(trainer, tmp_path / "run", sink=snapshots.append)
    assert hook is not None
    trainer.train()
    lines = ppg_lines(capsys.readouterr().err)
    assert len(lines) == 1 and "did not go through _compute_loss" in lines[0]
    assert trainer.state.global_step == 2 and not snapshots and not hook.active


def test_a_failing_sink_stops_recording_not_training(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    class Sink:
        closed = 0

        def __call__(self, snapshot: plane_trl.TokenSnapshot) -> None:
            raise OSError("disk full")

        def close(self) -> None:
            self.closed += 1

    sink = Sink()
    trainer = make_trainer(tmp_path, num_iterations=1, max_steps=2)
    plane_trl.watch(trainer, tmp_path / "run", sink=sink)
    trainer.train()
    lines = ppg_lines(capsys.readouterr().err)
    assert len(lines) == 1 and "disk full" in lines[0] and trainer.state.global_step == 2
    assert sink.closed == 1 and not set(vars(trainer)) & set(plane_trl._METHODS)


def test_import_does_not_need_trl() -> None:
    code = "import sys, ppg_viz, ppg_viz.trl; print(sorted({'trl', 'transformers'} & set(sys.modules)))"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"


# ---- the other loss types, gradient accumulation ----------------------------------------------------


@pytest.mark.parametrize("loss_type", ["grpo", "bnpo", "dr_grpo", "cispo", "sapo"])
def test_other_loss_types(tmp_path: Path, loss_type: str) -> None:
    overrides: dict[str, Any] = {"loss_type": loss_type}
    if loss_type == "cispo":
        overrides["epsilon_high"] = 1.2  # so that its weight cap acts on this tiny run
    trainer, snapshots = watched_run(tmp_path, max_steps=3, **overrides)
    logged = logged_by_step(trainer)
    if loss_type != "sapo":
        assert sum(s.counts.high for s in snapshots) > 0
    for snapshot in snapshots:
        assert set(snapshot.counts.as_trl_metrics()) == set(snapshot.rule.metric_names) == set(snapshot.trl_logged)
        for name, value in snapshot.counts.as_trl_metrics().items():
            assert abs(value - snapshot.trl_logged[name]) <= 1e-6 and abs(value - logged[snapshot.step][name]) <= 1e-6
        if loss_type == "cispo":
            assert np.all(snapshot.class_ids[snapshot.log_ratio <= 0] != PointClass.Q1_CLIPPED)
        if loss_type == "sapo":
            assert not np.isin(snapshot.class_ids, [PointClass.Q1_CLIPPED, PointClass.Q3_CLIPPED]).any()


def test_gradient_accumulation_off_policy_by_generation(tmp_path: Path) -> None:
    """num_iterations=1 but a generation batch spans 2 optimizer steps: TRL computes pi_old, not on-policy;
    two snapshots per step, whose mean is TRL's logged value."""
    trainer, snapshots = watched_run(
        tmp_path,
        num_iterations=1,
        max_steps=4,
        gradient_accumulation_steps=2,
        steps_per_generation=4,
        per_device_train_batch_size=4,
    )
    assert len(snapshots) == 8 and not any(s.on_policy for s in snapshots)
    logged = logged_by_step(trainer)
    for step in range(1, 5):
        mine = [s for s in snapshots if s.step == step]
        assert len(mine) == 2
        for name in mine[0].rule.metric_names:
            assert abs(np.mean([s.counts.as_trl_metrics()[name] for s in mine]) - logged[step][name]) <= 1e-6


# ---- slow: LLM-sized ------------------------------------------------------------------------------


@pytest.mark.slow
def test_a_million_tokens_keep_the_budget() -> None:
    """One micro-batch of 1024 completions x 1024 tokens through the hook's recording path (a stand-in
    trainer holding what the hook reads): the budget's even subsample, counts over every token."""
    import time
    from types import SimpleNamespace

    rows, width, generations = 1024, 1024, 8
    generator = torch.Generator().manual_seed(0)
    trainer = SimpleNamespace(
        model=SimpleNamespace(training=True),
        state=SimpleNamespace(global_step=0),
        _step=0,
        _metrics={},
        args=SimpleNamespace(steps_per_generation=1, gradient_accumulation_steps=1, seed=0),
        num_iterations=2,
        num_generations=generations,
        reward_weights=torch.ones(1),
        processing_class=toy.tokenizer(),
        accelerator=SimpleNamespace(process_index=0, num_processes=1),
    )
    rule = plane_trl.TrlClipRule(loss_type="dapo", epsilon_low=0.2, epsilon_high=0.28)
    facts = plane_trl.TrlRunFacts("trl.GRPOTrainer", {}, rule, {}, 0, 10_000)
    snapshots: list[plane_trl.TokenSnapshot] = []
    hook = plane_trl.TrlWatch(trainer, sink=snapshots.append, facts=facts)
    hook._wrapped = {"stand-in": None}  # active
    completion_ids = torch.randint(0, len(toy.WORDS), (rows, width), generator=generator)
    mask = (torch.arange(width) < torch.randint(1, width + 1, (rows, 1), generator=generator)).long()
    output = {"completion_ids": completion_ids}
    hook._tell_generation(output, torch.randint(0, 3, (rows, 1), generator=generator).float())
    inputs = {
        "completion_ids": completion_ids,
        "completion_mask": mask,
        "advantages": torch.randn(rows, generator=generator),
        "old_per_token_logps": -2.4 + 0.1 * torch.randn(rows, width, generator=generator),
        plane_trl.ROW_KEY: output[plane_trl.ROW_KEY],
    }
    logps = -2.4 + 0.1 * torch.randn(rows, width, generator=generator)
    entropies = torch.rand(rows, width, generator=generator) * 2.4
    start = time.perf_counter()
    hook._record(inputs, (logps, entropies), {})
    elapsed = time.perf_counter() - start
    (snapshot,) = snapshots
    assert snapshot.total_points == int(mask.sum()) > 400_000 and len(snapshot.advantages) == 10_000
    assert "10000 of" in snapshot.message and snapshot.counts.points == snapshot.total_points
    assert snapshot.counts.low > 0 and snapshot.counts.high > 0
    print(f"{snapshot.total_points} tokens recorded in {elapsed:.2f} s")


# ---- the recording: a run of the one run contract ----------------------------------------------


def recorded_point_facts(rrd: Path) -> set[str]:
    """The names of the per-point facts a selected point shows (``plane/points``' AnyValues)."""
    from rerun.chunk import RrdReader

    names: set[str] = set()
    for chunk in RrdReader(str(rrd)).stream():
        if chunk.entity_path.lstrip("/") == "plane/points":
            names |= set(chunk.to_record_batch().schema.names)
    return names


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Any, Path]:
    """``watch(trainer, out)`` as a user writes it: the run folder and run.rrd, no sink of one's own."""
    folder = tmp_path_factory.mktemp("recorded")
    trainer = make_trainer(folder)
    assert plane_trl.watch(trainer, folder / "run") is not None
    trainer.train()
    return trainer, folder / "run"


def test_watch_writes_a_run_folder_whose_clip_counts_are_trls_logged_ones(recorded_run: tuple[Any, Path]) -> None:
    from ppg_viz.rerun.rrd import read_run

    trainer, run_dir = recorded_run
    assert {"config.json", "progress.csv", "run.rrd"} <= {path.name for path in run_dir.iterdir()}
    run = read_run(run_dir / "run.rrd")
    points, upper, lower, region = (
        run.scalar(path)["value"].to_numpy()
        for path in ("counts/points", "counts/clip_upper", "counts/clip_lower", "counts/clip_region")
    )
    logged = [entry for _, entry in sorted(logged_by_step(trainer).items())]
    assert len(points) == len(logged) == 6, "one snapshot per _compute_loss call, one per optimizer step here"
    for row, entry in enumerate(logged):
        assert upper[row] / points[row] == pytest.approx(entry["clip_ratio/high_mean"], abs=1e-6)
        assert lower[row] / points[row] == pytest.approx(entry["clip_ratio/low_mean"], abs=1e-6)
        assert region[row] / points[row] == pytest.approx(entry["clip_ratio/region_mean"], abs=1e-6)
    assert upper.sum() + lower.sum() > 0, "3 iterations at lr 5e-2 clip some tokens"
    # The plane's classes are TRL's: as many clipped points drawn as counted (nothing subsampled here).
    classes = np.concatenate(run.points.sort_values("update")["class_id"].to_numpy())
    assert np.count_nonzero(classes == PointClass.Q1_CLIPPED) == upper.sum()
    assert np.count_nonzero(classes == PointClass.Q3_CLIPPED) == lower.sum()
    assert {"token", "position", "reward", "group", "completion"} <= {
        name.split(":")[-1] for name in recorded_point_facts(run_dir / "run.rrd")
    }
    progress = (run_dir / "progress.csv").read_text().splitlines()
    assert progress[0].startswith("epoch,completions,reward_mean") and len(progress) == 1 + 2, "two generation batches"
    assert '"source": "trl"' in (run_dir / "config.json").read_text()


def test_an_on_policy_run_says_so_on_the_plane_and_in_its_events(tmp_path: Path) -> None:
    from ppg_viz.rerun.rrd import read_run

    trainer = make_trainer(tmp_path, num_iterations=1, max_steps=2)
    plane_trl.watch(trainer, tmp_path / "run")
    trainer.train()
    run = read_run(tmp_path / "run" / "run.rrd")
    assert all(np.all(d == 0) for d in run.points["log_ratio"]), "pi_old is pi_theta: every d is 0"
    events = (tmp_path / "run" / "events.jsonl").read_text()
    assert '"kind": "on_policy"' in events and "on-policy" in events
    texts = [text for row in rrd_rows(tmp_path / "run" / "run.rrd", "plane/label", "Points2D:labels") for text in row]
    assert texts and all("on-policy" in text and "the clip cannot act" in text for text in texts), texts[:2]
    assert "num_iterations > 1" in events, "the events say how to get off-policy steps"


def test_the_completions_view_draws_each_completions_tokens_in_their_class(
    dapo_run: tuple[Any, list[plane_trl.TokenSnapshot]], recorded_run: tuple[Any, Path]
) -> None:
    from ppg_viz.trl.token_map import LINE_TOKENS, MAX_COMPLETIONS, token_map

    _, snapshots = dapo_run
    for snapshot in snapshots:
        drawn = token_map(snapshot)
        assert drawn is not None
        completions = np.unique(snapshot.completion_index)[:MAX_COMPLETIONS]
        keep = np.isin(snapshot.completion_index, completions)
        assert len(drawn.headers) == len(completions) and len(drawn.class_ids) == int(keep.sum())
        assert np.array_equal(drawn.class_ids, snapshot.class_ids[keep]), "each token in its plane class"
        assert np.array_equal(drawn.texts, snapshot.token_text[keep])
        assert np.array_equal(drawn.centers[:, 0], snapshot.position_in_completion[keep] % LINE_TOKENS + 0.5)
        assert all(f"#{c} " in header for c, header in zip(completions, drawn.headers, strict=True))
    # The recording: one completions map per snapshot, its classes the plane's.
    _, run_dir = recorded_run
    maps = [np.asarray(row) for row in rrd_rows(run_dir / "run.rrd", "completions/tokens", "Points2D:class_ids")]
    assert len(maps) == 6 and all(len(classes) > 0 for classes in maps)
    clipped = sum(int(np.isin(classes, [PointClass.Q1_CLIPPED, PointClass.Q3_CLIPPED]).sum()) for classes in maps)
    assert clipped > 0, "the clipped tokens are drawn in their completions"


def test_the_completions_view_says_why_it_is_empty_at_sequence_level(tmp_path: Path) -> None:
    from ppg_viz.trl.token_map import token_map

    _, snapshots = watched_run(tmp_path, importance_sampling_level="sequence", max_steps=2)
    assert snapshots and all(token_map(snapshot) is None for snapshot in snapshots)
