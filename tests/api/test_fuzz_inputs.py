"""Fuzzing the API's point-cloud validation and ``rfmpose predict``'s file readers.

Whatever arrives — any shape, dtype, magnitude, NaN/Inf, a corrupt or truncated file — the
answer is either clouds that are finite float32 ``(N, 3)`` with N ≥ 50 (and, from the model, a
finite pose with a valid rotation) or a one-line ``UserError``; never a raw exception and never
a NaN pose.
"""

from __future__ import annotations

import numpy as np
import pytest
from api_helpers import assert_rotation
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rfmpose.api import MIN_POINTS, PoseEstimator, validate_inputs, validate_points
from rfmpose.errors import UserError
from rfmpose.tasks.predict import load_inputs

FUZZ = settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

DTYPES = ["float16", "float32", "float64", "int32", "uint8", "bool", "complex64", "<U3"]


@st.composite
def arrays(draw, max_dims=3):
    """Arrays of a random shape and dtype, values of any magnitude, NaN/Inf sometimes."""
    shape = tuple(draw(st.lists(st.sampled_from([0, 1, 2, 3, 4, 49, 50, 64]), max_size=max_dims)))
    dtype = np.dtype(draw(st.sampled_from(DTYPES)))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    values = rng.normal(size=shape) * 10.0 ** draw(st.sampled_from([-3, 0, 3, 30, 300]))
    if values.size and draw(st.booleans()):
        values.reshape(-1)[rng.integers(values.size)] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    with np.errstate(all="ignore"):
        if dtype.kind == "U" and values.size > 4096:
            # float → str costs ~20 µs an element (5 min for a 64⁴ array): convert one block
            # and tile it to the drawn shape.
            return np.resize(values.reshape(-1)[:4096].astype(dtype), shape)
        return values.astype(dtype)


def _one_line(exc: BaseException) -> None:
    assert isinstance(exc, UserError), f"{type(exc).__name__}: {exc}"
    assert str(exc) and "\n" not in str(exc)


def _valid_clouds(clouds) -> None:
    for c in clouds:
        assert c.dtype == np.float32 and c.ndim == 2 and c.shape[1] == 3 and len(c) >= MIN_POINTS
        assert np.isfinite(c).all()


@FUZZ
@given(arrays())
def test_validate_points_accepts_only_finite_n_by_3(arr):
    try:
        out = validate_points(arr, 0)
    except Exception as exc:  # noqa: BLE001 - the point: which exception it is
        _one_line(exc)
        assert isinstance(exc, ValueError)
        return
    _valid_clouds([out])


@pytest.fixture(scope="module")
def estimator(fm_ckpt):
    return PoseEstimator.from_checkpoint(fm_ckpt, {"num_candidates": 2, "steps": 1})


@settings(max_examples=25, deadline=None)
@given(st.integers(50, 300), st.sampled_from([1e-4, 1.0, 1e3, 1e8, 1e20, 1e30]), st.integers(0, 2**32 - 1))
def test_the_model_gives_a_valid_pose_or_a_one_line_error(estimator, n, magnitude, seed):
    rng = np.random.default_rng(seed)
    pts = (rng.normal(size=(n, 3)) * magnitude * rng.uniform(0.01, 1) + rng.normal(size=3) * magnitude).astype(np.float32)
    try:
        pose = estimator.estimate(pts, "mug")
    except Exception as exc:  # noqa: BLE001
        _one_line(exc)
        assert any(text in str(exc) for text in ("non-finite pose", "m from the camera", "behind the camera", "spans",
                                                 "same point")), exc
        return
    assert_rotation(pose["R"])
    assert np.isfinite(pose["t"]).all()


def _read(path, category=None):
    cfg = {"predict": {"input": str(path), "category": category}}
    clouds, cats = load_inputs(cfg)
    return validate_inputs(clouds, cats)


@FUZZ
@given(arrays(max_dims=4), st.sampled_from(["npy", "npz", "npz-with-category"]), st.sampled_from(DTYPES + ["none"]))
def test_npy_and_npz_inputs_are_read_or_refused(tmp_path_factory, arr, kind, category_dtype):
    path = tmp_path_factory.mktemp("fuzz") / f"input.{kind[:3]}"
    category = "mug"
    if kind == "npy":
        np.save(path, arr)
    elif kind == "npz":
        np.savez(path, points=arr)
    else:
        m = arr.shape[0] if arr.ndim == 3 else 1
        names = np.array(["mug", "can", "bowl"] * (m // 3 + 1))[:m]
        if category_dtype == "none":
            cats = names
        elif category_dtype.startswith("<U"):
            cats = names.astype(category_dtype)  # "bowl" → "bow": an unknown category
        else:
            cats = np.arange(m).astype(category_dtype)
        np.savez(path, points=arr, category=cats)
        category = None
    try:
        clouds, names = _read(path, category)
    except Exception as exc:  # noqa: BLE001
        _one_line(exc)
        return
    _valid_clouds(clouds)
    assert len(names) == len(clouds)


def _ply_bytes(n, fmt, rng):
    pts = rng.normal(size=(n, 3)).astype("<f4")
    header = (f"ply\nformat {fmt} 1.0\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
              f"property uchar red\nend_header\n").encode()
    if fmt == "ascii":
        return header + "".join(f"{x} {y} {z} 7\n" for x, y, z in pts).encode()
    rec = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1")])
    rec["x"], rec["y"], rec["z"] = pts.T
    return header + rec.tobytes()


@FUZZ
@given(st.integers(0, 120), st.sampled_from(["ascii", "binary_little_endian"]), st.integers(0, 2**32 - 1),
       st.sampled_from(["intact", "truncate", "flip", "garbage"]))
def test_ply_inputs_are_read_or_refused(tmp_path_factory, n, fmt, seed, damage):
    rng = np.random.default_rng(seed)
    data = bytearray(_ply_bytes(n, fmt, rng))
    if damage == "truncate":
        data = data[: int(rng.integers(0, len(data)))]
    elif damage == "flip" and data:
        for i in rng.integers(0, len(data), size=3):
            data[i] = int(rng.integers(0, 256))
    elif damage == "garbage":
        data = bytearray(rng.integers(0, 256, size=200).astype(np.uint8).tobytes())
    path = tmp_path_factory.mktemp("fuzz") / "cloud.ply"
    path.write_bytes(bytes(data))
    try:
        clouds, _ = _read(path, "mug")
    except Exception as exc:  # noqa: BLE001
        _one_line(exc)
        return
    _valid_clouds(clouds)
    if damage == "intact":
        assert len(clouds[0]) == n
