"""A hub-free toy task for TRL's GRPOTrainer, for trying the plane (and for its tests and figure):
an 11-word tokenizer built in code, a small Qwen2 built from a config, the "count the a's"
reward and an in-memory prompt set. Nothing is downloaded; a run learns its reward on a CPU
in minutes (docs/grpo_figure.py)::

    from ppg_viz.trl import toy, watch
    trainer = toy.trainer("runs/grpo-toy/trainer", num_iterations=2, max_steps=200)
    watch(trainer, "runs/grpo-toy/run")
    trainer.train()

Needs ``pip install 'ppg-viz[trl]'``: it imports transformers, datasets and trl.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # nothing here comes from a hub
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import torch
from datasets import Dataset
from tokenizers import Tokenizer, models, pre_tokenizers
from transformers import PreTrainedTokenizerFast, Qwen2Config, Qwen2ForCausalLM

WORDS = ["<pad>", "<eos>", "a", "b", "c", "d", "e", "f", "g", "h", "i"]
"""The vocabulary: padding, end of sequence and nine letters."""
NUM_GENERATIONS = 4
"""Completions per prompt (GRPO's group)."""


def tokenizer() -> PreTrainedTokenizerFast:
    """An 11-word word-level tokenizer, built in code."""
    model = models.WordLevel({word: i for i, word in enumerate(WORDS)}, unk_token="a")
    built = Tokenizer(model)
    built.pre_tokenizer = pre_tokenizers.WhitespaceSplit()
    return PreTrainedTokenizerFast(tokenizer_object=built, pad_token="<pad>", eos_token="<eos>")


def model(seed: int = 0, *, hidden_size: int = 16, layers: int = 2) -> Qwen2ForCausalLM:
    """A Qwen2 of ``layers`` layers of width ``hidden_size``, from a config (random weights)."""
    torch.manual_seed(seed)
    config = Qwen2Config(
        vocab_size=len(WORDS),
        hidden_size=hidden_size,
        intermediate_size=2 * hidden_size,
        num_hidden_layers=layers,
        num_attention_heads=2,
        num_key_value_heads=1,
        max_position_embeddings=64,
        pad_token_id=0,
        eos_token_id=1,
        bos_token_id=1,
        tie_word_embeddings=True,
    )
    return Qwen2ForCausalLM(config)


def count_a(completions: list[str], **_: Any) -> list[float]:
    """The toy reward: how many "a" words a completion holds."""
    return [float(completion.split().count("a")) for completion in completions]


def prompts() -> Dataset:
    """16 two-letter prompts, in memory."""
    return Dataset.from_dict({"prompt": ["a b", "c d", "e f", "g h"] * 4})


def trainer(output_dir: str | Path, *, kind: str = "grpo", trainer_class: type | None = None, **overrides: Any) -> Any:
    """A small GRPOTrainer (``kind="rloo"``: RLOOTrainer) on the toy task, on the CPU;
    ``overrides`` go to GRPOConfig / RLOOConfig (``hidden_size`` and ``layers`` to the model)."""
    from trl import GRPOConfig, GRPOTrainer, RLOOConfig, RLOOTrainer

    shape = {name: overrides.pop(name) for name in ("hidden_size", "layers") if name in overrides}
    settings: dict[str, Any] = dict(
        output_dir=str(output_dir),
        use_cpu=True,
        bf16=False,
        beta=0.0,
        num_iterations=3,
        max_steps=6,
        per_device_train_batch_size=8,
        num_generations=NUM_GENERATIONS,
        max_completion_length=8,
        logging_steps=1,
        report_to=[],
        save_strategy="no",
        seed=0,
        learning_rate=5e-2,
        disable_tqdm=True,
    )
    settings.update(overrides)
    config_class, default_class = (GRPOConfig, GRPOTrainer) if kind == "grpo" else (RLOOConfig, RLOOTrainer)
    return (trainer_class or default_class)(
        model=model(**shape),
        reward_funcs=count_a,
        args=config_class(**settings),
        train_dataset=prompts(),
        processing_class=tokenizer(),
    )
