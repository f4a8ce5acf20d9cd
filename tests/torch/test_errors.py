"""Bad input to the torch embedder: a clear error naming what is wrong, before any write.

Each case checks the exception type and that its message names the offending thing; the cases
that pass ``out`` also check that ``out`` was not touched.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from amf_selector.torch import Embedder, GaussianNLL, NonFiniteEmbeddingError, write_chunks
from policies import OBS, A, ChunkPolicy, ConvPolicy, deterministic_mlp, gaussian_mlp

N = 10


def _obs(n: int = N) -> torch.Tensor:
    return torch.randn(n, OBS, generator=torch.Generator().manual_seed(0))


def _sentinel(shape: tuple[int, int]) -> np.ndarray:
    return np.full(shape, 42.0, np.float32)


# --- the head -----------------------------------------------------------------------------------


def test_head_name_not_in_model():
    with pytest.raises(ValueError, match=r"no submodule 'decoder.head'.*'0', '2', '4'"):
        Embedder(gaussian_mlp(), "decoder.head")


def test_head_module_not_in_model():
    with pytest.raises(ValueError, match="Linear.*is not a submodule of model"):
        Embedder(gaussian_mlp(), nn.Linear(8, 6))


def test_head_without_parameters():
    with pytest.raises(ValueError, match=r"head '3' \(Tanh\) has no parameters"):
        Embedder(gaussian_mlp(), "3")


def test_closed_form_needs_a_linear_head():
    with pytest.raises(ValueError, match="closed_form.*nn.Linear.*Conv1d"):
        Embedder(ConvPolicy(), "head", loss="mse", method="closed_form")


def test_lazy_head_not_initialised():
    model = nn.Sequential(nn.Linear(OBS, 4), nn.LazyLinear(2))
    with pytest.raises(ValueError, match="lazy module.*not initialised"):
        Embedder(model, "1", loss="mse")


def test_head_not_called_by_the_model():
    class Skips(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.unused = nn.Linear(OBS, 2 * A)
            self.used = nn.Linear(OBS, 2 * A)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.used(x)

    with pytest.raises(ValueError, match="head 'unused' was not called"):
        Embedder(Skips(), "unused")(_obs())


def test_head_called_twice():
    class Twice(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.head = nn.Linear(OBS, OBS)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.head(self.head(x))

    with pytest.raises(ValueError, match="head 'head' was called more than once"):
        Embedder(Twice(), "head", loss="mse")(_obs())


def test_prediction_not_depending_on_the_head():
    class Detached(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.head = nn.Linear(OBS, 2 * A)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.head(x).detach()

    with pytest.raises(ValueError, match="does not depend on the output of head 'head'"):
        Embedder(Detached(), "head")(_obs())


# --- the loss and its prediction --------------------------------------------------------------


def test_split_layout_needs_an_even_width():
    model = nn.Sequential(nn.Linear(OBS, 8), nn.Tanh(), nn.Linear(8, 3))
    with pytest.raises(ValueError, match=r"even last dimension.*\(10, 3\)"):
        Embedder(model, "2")(_obs())


def test_pair_layout_needs_a_pair():
    with pytest.raises(ValueError, match=r"\(mean, log_std\) pair.*tensor of shape \(10, 6\)"):
        Embedder(gaussian_mlp(), "4", loss=GaussianNLL(layout="pair"))(_obs())


def test_deterministic_loss_needs_one_tensor():
    class Pair(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.head = nn.Linear(OBS, A)

        def forward(self, x):
            return self.head(x), torch.zeros(A)

    with pytest.raises(ValueError, match="mse needs the prediction to be one tensor"):
        Embedder(Pair(), "head", loss="mse")(_obs())


def test_demo_needs_actions():
    with pytest.raises(ValueError, match="label='demo' needs actions="):
        Embedder(gaussian_mlp(), "4", label="demo")(_obs())


def test_demo_actions_of_the_wrong_shape():
    out = _sentinel((N, 6 * 9))
    with pytest.raises(
        ValueError, match=r"actions must have the prediction's shape \(10, 3\); got \(10, 4\)"
    ):
        Embedder(gaussian_mlp(), "4", label="demo").write(
            _obs(), out=out, actions=torch.zeros(N, 4)
        )
    assert np.all(out == 42.0)


def test_demo_actions_with_other_rows():
    with pytest.raises(ValueError, match=r"actions has 9 rows but inputs\[0\] has 10"):
        Embedder(gaussian_mlp(), "4", label="demo")(_obs(), actions=torch.zeros(9, A))


def test_sampled_needs_a_seed():
    with pytest.raises(ValueError, match="label='sampled' needs seed="):
        Embedder(gaussian_mlp(), "4", label="sampled")(_obs())


def test_unknown_names():
    with pytest.raises(ValueError, match="label must be one of"):
        Embedder(gaussian_mlp(), "4", label="hallucinated")
    with pytest.raises(ValueError, match="loss must be one of"):
        Embedder(gaussian_mlp(), "4", loss="huber")
    with pytest.raises(ValueError, match="embedding must be one of"):
        Embedder(gaussian_mlp(), "4", embedding="jacobian")
    with pytest.raises(ValueError, match="reduction must be one of"):
        GaussianNLL(reduction="max")


def test_callable_loss_is_demo_only_and_returns_one_loss_per_row():
    def total(prediction, actions):
        return (prediction - actions).abs().sum()  # a scalar, not per row

    with pytest.raises(ValueError, match="callable loss.*label='demo'"):
        Embedder(deterministic_mlp(), "2", loss=total, label="expected")
    with pytest.raises(
        ValueError, match=r"per-sample loss of shape \(10,\); got a tensor of shape \(\)"
    ):
        Embedder(deterministic_mlp(), "2", loss=total)(_obs(), actions=torch.zeros(N, A))


def test_mask_of_the_wrong_shape():
    model = ChunkPolicy()
    batch = {"observation.state": _obs()}
    embedder = Embedder(model, "action_head", loss="l1", label="demo", output=lambda r: r[0])
    with pytest.raises(ValueError, match=r"mask must have shape \(10, 5\).*got \(10, 4\)"):
        embedder(batch, actions=torch.zeros(N, 5, A), mask=torch.ones(N, 4, dtype=torch.bool))


# --- the inputs ----------------------------------------------------------------------------------


def test_numpy_inputs_are_refused():
    with pytest.raises(TypeError, match=r"inputs\[0\] is a numpy array.*torch.from_numpy"):
        Embedder(gaussian_mlp(), "4")(np.zeros((N, OBS), np.float32))


def test_rows_disagree_inside_a_dict():
    batch = {"observation.state": _obs(), "observation.environment_state": torch.zeros(7, 2)}
    with pytest.raises(
        ValueError, match=r"inputs\[0\]\['observation.environment_state'\] has 7 rows"
    ):
        Embedder(ChunkPolicy(), "action_head", loss="l1", output=lambda r: r[0])(batch)


def test_tensor_on_another_device():
    with pytest.raises(
        ValueError, match=r"inputs\[0\] is on meta but the embedder's head is on cpu"
    ):
        Embedder(gaussian_mlp(), "4")(torch.empty(N, OBS, device="meta"))
    with pytest.raises(ValueError, match="actions is on meta"):
        Embedder(gaussian_mlp(), "4", label="demo")(
            _obs(), actions=torch.empty(N, A, device="meta")
        )


# --- the destination -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("out", "error", "message"),
    [
        (np.zeros((N, 54), np.float64), TypeError, "out must be float32"),
        (
            np.zeros((N + 1, 54), np.float32),
            ValueError,
            r"shape \(10, 54\) for 10 rows; got \(11, 54\)",
        ),
        (np.zeros((N, 53), np.float32), ValueError, r"shape \(10, 54\)"),
        (np.zeros((N, 54, 1), np.float32), ValueError, r"shape \(10, 54\)"),
        (np.zeros((54, N), np.float32).T, ValueError, "C-contiguous"),
        (torch.zeros(N, 54), TypeError, "out must be a numpy array"),
    ],
    ids=["float64", "rows", "columns", "3-d", "fortran", "tensor"],
)
def test_bad_out(out, error, message):
    with pytest.raises(error, match=message):
        Embedder(gaussian_mlp(), "4").write(_obs(), out=out)


def test_read_only_out():
    out = _sentinel((N, 54))
    out.flags.writeable = False
    with pytest.raises(ValueError, match="read-only"):
        Embedder(gaussian_mlp(), "4").write(_obs(), out=out)


def test_out_width_of_features_checked_before_the_first_copy():
    out = _sentinel((N, 5))
    with pytest.raises(ValueError, match=r"out has 5 columns but the embedding has 8"):
        Embedder(gaussian_mlp(), "4", embedding="features", chunk_rows=3).write(_obs(), out=out)
    assert np.all(out == 42.0)


# --- non-finite embeddings ---------------------------------------------------------------------


def test_non_finite_rows_are_named():
    obs = _obs(20)
    obs[3, 0] = float("nan")
    obs[11, 2] = float("nan")
    with pytest.raises(
        NonFiniteEmbeddingError, match=r"2 embedding row\(s\) are not finite.*rows 3, 11"
    ) as info:
        Embedder(gaussian_mlp(), "4")(obs)
    assert info.value.rows == [3, 11] and info.value.count == 2


def test_non_finite_chunk_is_not_copied():
    obs = _obs(20)
    obs[13, 1] = float("nan")
    out = _sentinel((20, 54))
    with pytest.raises(
        NonFiniteEmbeddingError, match=r"rows \[10, 15\) \(later rows unchecked\).*rows 13"
    ) as info:
        Embedder(gaussian_mlp(), "4", chunk_rows=5).write(obs, out=out)
    assert info.value.chunk == (10, 15)
    assert np.all(np.isfinite(out[:10])) and not np.all(out[:10] == 42.0)  # chunks before it
    assert np.all(out[10:] == 42.0)  # the bad chunk and everything after: untouched


# --- the copy step is closed on every exit path --------------------------------------------------


class RecordingCopy:
    """A ChunkCopy that records what it was asked to do."""

    def __init__(self) -> None:
        self.events: list[str] = []

    def prepare(self, dim: int) -> None:  # noqa: D102
        self.events.append(f"prepare {dim}")

    def __call__(self, start: int, stop: int, rows: torch.Tensor) -> None:  # noqa: D102
        self.events.append(f"copy {start}:{stop}")

    def close(self) -> None:  # noqa: D102
        self.events.append("close")


@pytest.mark.parametrize(
    "failure", [None, NonFiniteEmbeddingError([1], 1, (0, 1), 1), KeyboardInterrupt()]
)
def test_copy_is_closed_on_success_error_and_interrupt(failure):
    copy = RecordingCopy()

    def compute(start: int, stop: int) -> torch.Tensor:
        if start == 4 and failure is not None:
            raise failure
        return torch.zeros(stop - start, 3)

    if failure is None:
        write_chunks(compute, 10, 4, copy)
        assert copy.events == ["prepare 3", "copy 0:4", "copy 4:8", "copy 8:10", "close"]
    else:
        with pytest.raises(type(failure)):
            write_chunks(compute, 10, 4, copy)
        assert copy.events == ["prepare 3", "copy 0:4", "close"]


def test_embedder_write_closes_a_given_copy_on_error():
    obs = _obs()
    obs[6, 0] = float("nan")
    copy = RecordingCopy()
    out = _sentinel((N, 54))
    with pytest.raises(NonFiniteEmbeddingError):
        Embedder(gaussian_mlp(), "4", chunk_rows=4).write(obs, out=out, copy=copy)
    assert copy.events == ["prepare 54", "copy 0:4", "close"]
