"""What :func:`ppg_viz.trl.watch` costs TRL's GRPOTrainer: a training step's time with and without
it, same seed, arms alternated in one run, on a tiny Qwen2 and on one of about 10M parameters.

Each arm builds a fresh model from a config (no hub), a word-level tokenizer built in code and a
GRPOTrainer (dapo loss, num_iterations=2: every other step generates, and the steps between reuse
the batch off-policy), and trains ``steps`` optimizer steps. A step's time is TRL's own
``step_time`` (generation, scoring, the loss and its backward: the hook runs inside it); the
first ``warmup`` steps of each arm are left out. The watched arm records as a user's one line
does (``watch(trainer, out)``: the run folder, run.rrd, every snapshot's points up to
``max_points``, the recording in its own process). Torch uses one thread.

A round runs both arms back to back (their order alternates); its ratio is the watched arm's
seconds over the plain arm's, summed over the same steps (training is bit-identical with and
without the plane, so step i does the same work in both). The table prints the median over
rounds, and the same for the steps that do not generate, the shortest, where a fixed cost
weighs most. Beside them, the hook's own seconds per step on the training thread
(``TrlWatch.busy_secs``).

    python bench/trl_overhead.py                       # both models, 5 rounds
    python bench/trl_overhead.py --models tiny --rounds 9 --steps 24
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import csv
import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import tyro

Size = Literal["tiny", "10m"]


@dataclass(frozen=True)
class Args:
    models: tuple[Size, ...] = ("tiny", "10m")
    """tiny: hidden 16, 2 layers, 11 words (~5k parameters); 10m: hidden 256, 8 layers, 4096 words."""
    rounds: int = 5
    steps: int = 16
    """Optimizer steps per arm, warm-up included."""
    warmup: int = 2
    """Steps left out at each arm's start (the first generation, the recording process's start)."""
    max_points: int = 20_000
    seed: int = 0


@dataclass(frozen=True)
class Shape:
    words: int
    hidden: int
    layers: int
    intermediate: int
    heads: int
    completion_tokens: int
    batch: int


SHAPES: dict[Size, Shape] = {
    "tiny": Shape(words=11, hidden=16, layers=2, intermediate=32, heads=2, completion_tokens=8, batch=8),
    "10m": Shape(words=4096, hidden=256, layers=8, intermediate=1024, heads=4, completion_tokens=32, batch=16),
}


def build(shape: Shape, seed: int, folder: Path) -> Any:
    import torch
    from datasets import Dataset
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast, Qwen2Config, Qwen2ForCausalLM
    from trl import GRPOConfig, GRPOTrainer

    words = ["<pad>", "<eos>"] + [f"w{i}" for i in range(shape.words - 2)]
    built = Tokenizer(models.WordLevel({word: i for i, word in enumerate(words)}, unk_token="w0"))
    built.pre_tokenizer = pre_tokenizers.WhitespaceSplit()
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=built, pad_token="<pad>", eos_token="<eos>")
    torch.manual_seed(seed)
    model = Qwen2ForCausalLM(
        Qwen2Config(
            vocab_size=shape.words,
            hidden_size=shape.hidden,
            intermediate_size=shape.intermediate,
            num_hidden_layers=shape.layers,
            num_attention_heads=shape.heads,
            num_key_value_heads=max(1, shape.heads // 2),
            max_position_embeddings=128,
            pad_token_id=0,
            eos_token_id=1,
            bos_token_id=1,
            tie_word_embeddings=True,
        )
    )

    def reward(completions: list[str], **kwargs: Any) -> list[float]:
        return [float(len(completion.split())) for completion in completions]

    prompts = [f"w{i} w{i + 1}" for i in range(2, 34, 2)]
    args = GRPOConfig(
        output_dir=str(folder),
        use_cpu=True,
        bf16=False,
        beta=0.0,
        num_iterations=2,
        max_steps=0,
        per_device_train_batch_size=shape.batch,
        num_generations=4,
        max_completion_length=shape.completion_tokens,
        logging_steps=1,
        report_to=[],
        save_strategy="no",
        seed=seed,
        learning_rate=1e-3,
        disable_tqdm=True,
    )
    return GRPOTrainer(
        model=model,
        reward_funcs=reward,
        args=args,
        train_dataset=Dataset.from_dict({"prompt": prompts * 8}),
        processing_class=tokenizer,
    )


def time_arm(args: Args, size: Size, watched: bool, folder: Path) -> tuple[list[float], list[bool], int, int, float]:
    """Step times after the warm-up, which of them generated, the model's parameter count, the
    tokens the loss saw per step, and the hook's own seconds per step (``TrlWatch.busy_secs``)."""
    from ppg_viz import trl as plane_trl

    arm = folder / f"{size}-{watched}-{time.monotonic_ns()}"
    trainer = build(SHAPES[size], args.seed, arm / "trainer")
    trainer.args.max_steps = args.steps
    tokens: list[int] = []
    hook = None
    if watched:
        hook = plane_trl.watch(trainer, arm / "run", max_points=args.max_points)
        assert hook is not None
    trainer.train()
    if watched:
        with open(arm / "run" / "progress.csv", newline="") as handle:
            tokens = [int(row["tokens"]) for row in csv.DictReader(handle)]
    logged = [entry for entry in trainer.state.log_history if "step_time" in entry]
    times = [entry["step_time"] for entry in logged]
    generated = ["num_tokens" in entry for entry in logged]  # TRL logs its generation metrics on those steps
    parameters = sum(parameter.numel() for parameter in trainer.model.parameters())
    busy = hook.busy_secs / args.steps if hook is not None else 0.0
    skip = args.warmup
    return times[skip:], generated[skip:], parameters, sum(tokens) // args.steps if tokens else 0, busy


def main(args: Args) -> None:
    import torch

    torch.set_num_threads(1)
    print(
        f"{'model':>6} {'params':>10} {'tokens/step':>11} {'plain s/step':>13} {'watched s/step':>15} {'ratio':>7} "
        f"{'reuse-step ratio':>16} {'hook s/step':>12} {'hook/plain':>10}"
    )
    with tempfile.TemporaryDirectory() as temporary:
        folder = Path(temporary)
        for size in args.models:
            ratios, reuse_ratios, plain_means, watched_means, busy = [], [], [], [], []
            parameters, tokens = 0, 0
            for round_index in range(args.rounds):
                order = (False, True) if round_index % 2 == 0 else (True, False)
                arms = {}
                for watched in order:
                    times, generated, parameters, seen, hook_secs = time_arm(args, size, watched, folder)
                    arms[watched] = (times, generated)
                    tokens = max(tokens, seen)
                    if watched:
                        busy.append(hook_secs)
                (plain, generated), (watched_times, _) = arms[False], arms[True]
                steps = min(len(plain), len(watched_times))
                reuse = [i for i in range(steps) if not generated[i]]
                ratios.append(sum(watched_times[:steps]) / sum(plain[:steps]))
                reuse_ratios.append(sum(watched_times[i] for i in reuse) / sum(plain[i] for i in reuse))
                plain_means.append(sum(plain[:steps]) / steps)
                watched_means.append(sum(watched_times[:steps]) / steps)
            plain_step, hook = statistics.median(plain_means), statistics.median(busy)
            print(
                f"{size:>6} {parameters:>10,} {tokens:>11} {plain_step:>13.4f} {statistics.median(watched_means):>15.4f} "
                f"{statistics.median(ratios):>7.3f} {statistics.median(reuse_ratios):>16.3f} {hook:>12.5f} "
                f"{hook / plain_step:>10.3f}"
            )


if __name__ == "__main__":
    main(tyro.cli(Args))
