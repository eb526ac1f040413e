"""Where a model comes from: a `gtauav train` checkpoint, a folder of precomputed embeddings, or a model
(an Encoder in memory, or the untrained backbone the CLI's --backbone asks for, built only once the inputs
are checked). eval, localize, index and locate take one :class:`ModelSource` and resolve it here."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import UsageError

OPTION = {"checkpoint": "--checkpoint", "embeddings": "--embeddings", "model": "--backbone"}  # as errors name them


class LazyModel:
    """A model built only when it is needed, once the queries, positives and images have been checked
    (the CLI's --backbone: building and loading weights takes seconds and hundreds of MB)."""

    def __init__(self, build):
        self.build = build


@dataclass(frozen=True, eq=False)
class ModelSource:
    """Exactly one of a checkpoint, an embeddings folder and a model (an Encoder or a LazyModel)."""

    checkpoint: Path | None = None
    embeddings: Path | None = None
    model: Any = None

    @classmethod
    def one_of(cls, checkpoint: Path | None = None, embeddings: Path | None = None, model=None,
               accepts: tuple[str, ...] = ("checkpoint", "embeddings", "model")) -> "ModelSource":
        """The source given, refused in one line unless exactly one of those ``accepts`` names is given.

        Args:
            checkpoint: a `gtauav train` checkpoint.
            embeddings: a folder of precomputed embeddings (evaluate/embeddings.py).
            model: an Encoder or a LazyModel.
            accepts: the kinds the command takes.

        Raises:
            UsageError: none or several given, or one the command does not take, naming the options.
        """
        given = [k for k, v in (("checkpoint", checkpoint), ("embeddings", embeddings), ("model", model)) if v is not None]
        if len(given) != 1 or given[0] not in accepts:
            names = [OPTION[k] for k in accepts]
            raise UsageError(f"give exactly one of {', '.join(names[:-1])} and {names[-1]}")
        return cls(checkpoint=checkpoint, embeddings=embeddings, model=model)

    @property
    def kind(self) -> str:
        """checkpoint, embeddings or model."""
        return "checkpoint" if self.checkpoint is not None else "embeddings" if self.embeddings is not None else "model"

    def resolve(self) -> tuple[Any, dict]:
        """The model, loaded or built (torch), and what a report records of it: backbone, img_size, init, and a
        checkpoint's epoch and step."""
        if self.embeddings is not None:
            raise UsageError(f"{self.embeddings}: precomputed embeddings have no model; give --checkpoint or --backbone")
        if self.checkpoint is not None:
            from ..learn.model import load_checkpoint  # torch

            model, ckpt = load_checkpoint(self.checkpoint)
            info = {"epoch": ckpt.get("epoch"), "step": ckpt.get("step")}
        else:
            model = self.model.build() if isinstance(self.model, LazyModel) else self.model
            info = {}
        return model, {"backbone": model.config["backbone"], "img_size": model.config["img_size"],
                       "init": model.config.get("init", {"kind": "unrecorded"}), **info}
