"""What :func:`ppg_viz.trl.watch` costs TRL's GRPOTrainer: a training step's time with and without
it, same seed, arms alternated in one run, on a tiny Qwen2 and on one of about 10M parameters.

Each arm builds a fresh model from a config (no hub), a word-level tokenizer built in code and a
GRPOTrainer (dapo loss, num_iterations=2, so half the steps are off-policy), and trains
``steps`` optimizer steps. A step's time is TRL's own ``step_time`` (generation, scoring, the
loss and its backward: the hook runs inside it); the first step of each arm is left out
(warm-up), the rest pooled over rounds and their median compared. The watched arm records as a
user's one line does (``watch(trainer, out)``: the run folder and run.rrd, every snapshot's
points up to ``max_points``). Torch uses one thread. Beside the
step times it prints the hook's own seconds per step (``TrlWatch.busy_secs``): on a shared
machine a difference of two noisy step times says less than that.

    python bench/trl_overhead.py                       # both models, 3 rounds
    python bench/trl_overhead.py --models tiny --rounds 5 --steps 12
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
    rounds: int = 3
    steps: int = 8
    """Optimizer steps per arm (the first is warm-up)."""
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


def time_arm(args: Args, size: Size, watched: bool, folder: Path) -> tuple[list[float], int, int, float]:
    """Step times after the first, the model's parameter count, the tokens the loss saw per step, and
    the hook's own seconds per step (``TrlWatch.busy_secs``, steadier than a difference of step times)."""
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
    times = [entry["step_time"] for entry in trainer.state.log_history if "step_time" in entry]
    parameters = sum(parameter.numel() for parameter in trainer.model.parameters())
    busy = hook.busy_secs / args.steps if hook is not None else 0.0
    return times[1:], parameters, sum(tokens) // args.steps if tokens else 0, busy


def main(args: Args) -> None:
    import torch

    torch.set_num_threads(1)
    print(
        f"{'model':>6} {'params':>10} {'tokens/step':>11} {'plain s/step':>13} {'watched s/step':>15} {'ratio':>7} "
        f"{'hook s/step':>12} {'hook/plain':>10}"
    )
    with tempfile.TemporaryDirectory() as temporary:
        folder = Path(temporary)
        for size in args.models:
            secs: dict[bool, list[float]] = {False: [], True: []}
            parameters, tokens, busy = 0, 0, []
            for round_index in range(args.rounds):
                order = (False, True) if round_index % 2 == 0 else (True, False)
                for watched in order:
                    times, parameters, seen, hook_secs = time_arm(args, size, watched, folder)
                    secs[watched].extend(times)
                    tokens = max(tokens, seen)
                    if watched:
                        busy.append(hook_secs)
            plain, watched = statistics.median(secs[False]), statistics.median(secs[True])
            hook = statistics.median(busy)
            print(
                f"{size:>6} {parameters:>10,} {tokens:>11} {plain:>13.4f} {watched:>15.4f} {watched / plain:>7.3f} "
                f"{hook:>12.5f} {hook / plain:>10.3f}"
            )


if __name__ == "__main__":
    main(tyro.cli(Args))
