"""encode/: one source of a model for every command that embeds, and one embed function."""

import cv2
import numpy as np
import pytest
import torch

from gtauav_build.cluster.executor import SERIAL, Executor
from gtauav_build.encode.embed import embed
from gtauav_build.encode.source import LazyModel, ModelSource
from gtauav_build.errors import UsageError
from gtauav_build.learn.model import build_model, save_checkpoint


@pytest.mark.parametrize("given, accepts, message", [
    ({}, ("checkpoint", "embeddings", "model"), "give exactly one of --checkpoint, --embeddings and --backbone"),
    ({"checkpoint": "a.pt", "model": object()}, ("checkpoint", "embeddings", "model"), "exactly one of"),
    ({"embeddings": "emb/"}, ("checkpoint", "model"), "give exactly one of --checkpoint and --backbone"),
])
def test_a_command_takes_exactly_one_source_it_accepts(given, accepts, message):
    with pytest.raises(UsageError, match=message):
        ModelSource.one_of(**given, accepts=accepts)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return build_model("mobilenetv3_small_100", 32).eval()


def test_a_checkpoint_resolves_to_its_weights_and_its_epoch(model, tmp_path):
    save_checkpoint(tmp_path / "m.pt", model, {"epoch": 3, "step": 42})
    loaded, info = ModelSource.one_of(checkpoint=tmp_path / "m.pt").resolve()
    assert (info["epoch"], info["step"], info["backbone"], info["img_size"]) == (3, 42, "mobilenetv3_small_100", 32)
    for key, value in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key


def test_a_lazy_model_is_built_only_on_resolve():
    built = []
    source = ModelSource.one_of(model=LazyModel(lambda: built.append(1) or build_model("mobilenetv3_small_100", 32)))
    assert source.kind == "model" and not built
    model, info = source.resolve()
    assert built == [1] and info["init"]["kind"] == "random" and model.config["img_size"] == 32


def test_embedding_here_and_on_an_executor_give_the_same_bytes(model, tmp_path):
    """SERIAL embeds in this process; any other executor in shards written to ``work`` (the code path --dask
    takes), which must give the same float32 bytes, L2-normalised."""
    rng = np.random.default_rng(0)
    paths = []
    for i in range(5):
        paths.append(tmp_path / f"v{i}.png")
        cv2.imwrite(str(paths[-1]), rng.integers(0, 256, (40, 48, 3), dtype=np.uint8))
    here = embed(model, paths, "drone", SERIAL, batch_size=2, device="cpu")
    sharded = embed(model, paths, "drone", Executor(), batch_size=2, device="cpu", work=tmp_path / "work")
    assert here.dtype == np.float32 and here.shape[0] == 5
    np.testing.assert_allclose(np.linalg.norm(here, axis=1), 1.0, rtol=1e-5)
    assert here.tobytes() == sharded.tobytes()
    assert len(list((tmp_path / "work").glob("drone-*.npy"))) == 1  # 5 images, 8 batches of 2 a shard: one shard
    with pytest.raises(TypeError, match="give cluster.executor.SERIAL"):
        embed(model, paths, "drone", None)
