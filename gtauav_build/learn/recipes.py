"""Named training recipes: the official Game4Loc settings in one flag (`gtauav train --recipe NAME`).

From the official repository's train.sh and train_gta.py Configuration (AAAI'25,
GTA-UAV): ViT-B/16 with RoPE, one register token and global average pooling
(timm `vit_base_patch16_rope_reg1_gap_256.sbb_in1k`, ImageNet-1k weights from
timm's hub) at 384 px, batch 64, AdamW lr 1e-4, weighted-InfoNCE with k = 5,
5 epochs cross-area and 20 same-area, mixed precision, gradient clipping at 100,
cosine schedule after a warm-up of 0.1 epoch; logit scale initialised at
log(1 / 0.07) as in Sample4Geo. The InfoNCE baseline of the paper's Table 2 is
label-smoothed (0.1), so under a recipe `--loss infonce` gets
--label-smoothing 0.1 unless it is given.

A recipe only fills in options the command line leaves out; every value is
logged with where it came from, and recorded in the run (config.train).
"""

from __future__ import annotations

from ..errors import UsageError

_GAME4LOC = {
    "backbone": "vit_base_patch16_rope_reg1_gap_256.sbb_in1k",
    "pretrained": True,
    "hub": True,
    "img_size": 384,
    "batch_size": 64,
    "lr": 1e-4,
    "loss": "weighted-infonce",
    "k": 5.0,
    "temperature": 0.07,
    "clip": 100.0,
    "warmup_epochs": 0.1,
    "precision": "auto",
    "sampler": "mes",
    "train_pairs": "positive+semipositive",
}
RECIPES = {
    "game4loc-cross": {**_GAME4LOC, "epochs": 5},
    "game4loc-same": {**_GAME4LOC, "epochs": 20},
}
INFONCE_SMOOTHING = 0.1  # the official InfoNCE (Sample4Geo's cross entropy with label_smoothing=0.1)


def apply_recipe(name: str | None, given: dict, explicit: set[str]) -> tuple[dict, list[str]]:
    """A recipe's values under the options given on the command line.

    Args:
        name: the recipe (learn/recipes.py RECIPES), or None.
        given: every option's value as click parsed it.
        explicit: the options given on the command line (they win).

    Returns:
        (options, lines saying where each recipe value came from).

    Raises:
        UsageError: an unknown recipe.
    """
    if name is None:
        return dict(given), []
    if name not in RECIPES:
        raise UsageError(f"--recipe {name!r}: choose one of {', '.join(RECIPES)}")
    out, lines = dict(given), []
    for key, value in RECIPES[name].items():
        if key in explicit:
            lines.append(f"{key} = {given[key]!r} (given; the recipe's is {value!r})")
        else:
            out[key] = value
            lines.append(f"{key} = {value!r} (recipe {name})")
    if "pretrained" in explicit and not out.get("pretrained") and "hub" not in explicit and out.get("hub"):
        out["hub"] = False  # the recipe's hub is where its pretrained weights come from: none are wanted
        lines.append("hub = False (--no-pretrained given: no weights to fetch)")
    if "label_smoothing" not in explicit:
        out["label_smoothing"] = INFONCE_SMOOTHING if out.get("loss") == "infonce" else 0.0
        lines.append(f"label_smoothing = {out['label_smoothing']!r} (recipe {name}: 0.1 for InfoNCE, as the official "
                     "code trains it; 0 for weighted-InfoNCE)")
    out["recipe"] = name
    return out, lines
