"""The Python API: poses of object point clouds in two lines.

    from rfmpose import PoseEstimator
    pose = PoseEstimator.from_checkpoint().estimate(points, "mug")   # pose["R"], pose["t"]

:class:`PoseEstimator` wraps a trained flow-matching (``stage=fm``), PPO (``stage=ppo``) or
scorer (``stage=scorer``) checkpoint. Clouds are metres in the camera frame, any number N ≥ 50 of finite points; each is
resampled to the model's number of points (without replacement when there are more, with
replacement when fewer, as the evaluation protocol's crops do). Each object's resampling and prior
draws are seeded from the run seed and the cloud itself (:func:`object_seed`), so a cloud gets
the same pose alone, in any batch, in any order.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rfmpose.config import int_setting
from rfmpose.categories import CATEGORIES, category_index
from rfmpose.errors import UserError
from rfmpose.inference.named_models import BUNDLED_MODEL

#: The bundled default model (trained by the maintainers, shipped with the package).
DEFAULT_MODEL = BUNDLED_MODEL  # ``PoseEstimator.from_checkpoint()`` without a path

#: Fewest points an object cloud may have (the protocol drops instances below this).
MIN_POINTS = 50

#: Points per object when the checkpoint does not say how many the model was trained with.
DEFAULT_NUM_POINTS = 512

#: Farthest an object may be from the camera, in metres (depth sensors reach a few metres).
MAX_DISTANCE_M = 10.0

#: Largest extent of an object's cloud, in metres (anything on a table is smaller), measured
#: between the 5th and 95th percentiles so that a few stray points (a mask that bleeds onto the
#: wall behind) do not count.
MAX_EXTENT_M = 3.0

#: Nearest an object's cloud may be (its median point), in metres: depth sensors see nothing
#: closer than a few centimetres, so a nearer cloud is in another unit (a metre depth read as
#: millimetres, a cloud scaled by 0.001).
MIN_DISTANCE_M = 0.05

#: Smallest extent of an object's cloud (5th to 95th percentile), in metres: the smallest object
#: of any category is centimetres across.
MIN_EXTENT_M = 0.005


class InputError(UserError, ValueError):
    """A bad point cloud or category; the message names the object index and the problem."""


def _object(i: int | None) -> str:
    return "points" if i is None else f"object {i}"


def validate_points(points: Any, index: int | None = None) -> np.ndarray:
    """A cloud as a float32 ``(N, 3)`` array, checked.

    Args:
        points: Array-like ``(N, 3)`` of real numbers (metres, camera frame).
        index: Object index, named in the error message.

    Raises:
        InputError: Not array-like, not float numbers (integers are refused: metres are not
            integers), not ``(N, 3)``, NaN/Inf, coordinates beyond float32's range, N < 50, or a
            cloud no object on a table could give (:func:`check_plausible`).
    """
    who = _object(index)
    if hasattr(points, "detach") and hasattr(points, "cpu"):  # a torch tensor
        points = points.detach().cpu().numpy()
    try:
        arr = np.asarray(points)
    except Exception as exc:  # ragged nested lists and other non-arrays
        raise InputError(f"{who}: cannot be read as an array ({type(exc).__name__}: {exc})") from None
    if arr.dtype.kind in "iu":
        raise InputError(f"{who}: integer coordinates ({arr.dtype}); expected float (N, 3) points in metres "
                         "(integer depth is usually millimetres: divide by 1000)")
    if arr.dtype.kind != "f":
        raise InputError(f"{who}: dtype {arr.dtype} is not a real number type; expected float (N, 3) "
                         f"points in metres")
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(f"{who}: shape {tuple(arr.shape)}; expected (N, 3) points with N >= {MIN_POINTS}")
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        raise InputError(f"{who}: {int(bad.sum())} of {len(arr)} points are NaN or Inf (first at row "
                         f"{int(np.argmax(bad))}); remove invalid depth before estimating")
    if len(arr) < MIN_POINTS:
        raise InputError(f"{who}: {len(arr)} points; at least {MIN_POINTS} are needed")
    with np.errstate(over="ignore"):
        out = arr.astype(np.float32, copy=False)
    if out is not arr and not np.isfinite(out).all():
        raise InputError(f"{who}: coordinates up to {float(np.abs(arr).max()):.3g} do not fit in float32; "
                         f"expected points in metres")
    check_plausible(out, who)
    return out


def check_plausible(points: np.ndarray, who: str = "points") -> None:
    """Refuse a finite ``(N, 3)`` cloud that no object on a table gives: its median farther than
    :data:`MAX_DISTANCE_M` or nearer than :data:`MIN_DISTANCE_M`, behind the camera (median
    z <= 0: another camera convention than OpenCV's), its bulk wider than :data:`MAX_EXTENT_M`
    (millimetres, or the whole scene) or narrower than :data:`MIN_EXTENT_M` (a smaller unit than
    metres), or degenerate (all points equal, or on one line).

    Raises:
        InputError: Naming ``who`` and what is wrong.
    """
    pts = points.astype(np.float64)
    centre = pts.mean(0)
    low, median, high = np.percentile(pts, [5, 50, 95], axis=0)
    distance, extent = float(np.linalg.norm(median)), float((high - low).max())
    if distance > MAX_DISTANCE_M:
        raise InputError(f"{who}: the cloud is {distance:.3g} m from the camera; expected an object within "
                         f"{MAX_DISTANCE_M:g} m: are the points metres (not millimetres)?")
    if extent > MAX_EXTENT_M:
        raise InputError(f"{who}: the cloud spans {extent:.3g} m (5th to 95th percentile); an object on a table spans less than "
                         f"{MAX_EXTENT_M:g} m: are the points metres, and the object's only?")
    spread = np.linalg.eigvalsh(np.cov((pts - centre).T))[::-1]  # variances along the principal axes
    if spread[0] <= 1e-14:
        raise InputError(f"{who}: all {len(pts)} points are the same point; expected the object's surface")
    if spread[1] <= 1e-10 * spread[0]:
        raise InputError(f"{who}: the points lie on one line; expected the object's surface")
    if median[2] <= 0:
        raise InputError(f"{who}: the cloud is behind the camera (median z = {median[2]:.3g} m); rfmpose's camera frame "
                         "is OpenCV's (x right, y down, z forward: an object in view has z > 0): a cloud in OpenGL's "
                         "frame (y up, looking down -z) converts by flipping y and z, points * [1, -1, -1]")
    if distance < MIN_DISTANCE_M:
        raise InputError(f"{who}: the cloud is {distance:.3g} m from the camera; expected an object at least "
                         f"{MIN_DISTANCE_M:g} m away: are the points metres (a depth in metres read as millimetres, "
                         "or a cloud scaled by 0.001)?")
    if extent < MIN_EXTENT_M:
        raise InputError(f"{who}: the cloud spans {extent:.3g} m (5th to 95th percentile); an object spans at least "
                         f"{MIN_EXTENT_M:g} m: are the points metres?")


def validate_category(category: Any, index: int | None = None) -> int:
    """Index of a category name in :data:`rfmpose.categories.CATEGORIES`.

    Raises:
        InputError: Not a string, or an unknown name (the known ones are listed).
    """
    who = "category" if index is None else f"object {index}"
    if isinstance(category, bytes):
        category = category.decode("utf-8", "replace")
    if isinstance(category, np.ndarray) and category.ndim == 0:
        category = category.item()
    if not isinstance(category, str):
        raise InputError(f"{who}: category {category!r} is not a string; expected one of: "
                         f"{', '.join(CATEGORIES)}")
    try:
        return category_index(category)
    except ValueError as exc:
        raise InputError(f"{who}: {exc}") from None


def validate_inputs(points_list: Sequence[Any], categories: Sequence[Any] | str) -> tuple[list[np.ndarray], list[str]]:
    """Checked clouds and category names of a batch (one category string applies to all).

    Raises:
        InputError: An empty batch, a count mismatch, or a bad cloud or category (naming its index).
    """
    if isinstance(points_list, np.ndarray) and points_list.ndim == 3:
        points_list = list(points_list)
    if isinstance(points_list, (str, bytes)) or not isinstance(points_list, Sequence):
        raise InputError(f"points: expected a list of (N, 3) clouds, got {type(points_list).__name__}")
    if len(points_list) == 0:
        raise InputError("points: no objects given")
    if isinstance(categories, (str, bytes)) or (isinstance(categories, np.ndarray) and categories.ndim == 0):
        categories = [categories] * len(points_list)
    elif categories is None or isinstance(categories, Mapping) or not isinstance(categories, Iterable):
        raise InputError(f"categories: expected a category name or one name per cloud, got "
                         f"{type(categories).__name__}; known categories: {', '.join(CATEGORIES)}")
    categories = list(categories)
    if len(categories) != len(points_list):
        raise InputError(f"{len(points_list)} clouds but {len(categories)} categories; give one "
                         f"category per cloud")
    clouds = [validate_points(p, i) for i, p in enumerate(points_list)]
    names = [CATEGORIES[validate_category(c, i)] for i, c in enumerate(categories)]
    return clouds, names


def object_seed(seed: int, cloud: np.ndarray) -> int:
    """The seed of one object's random streams (resampling and prior draws): a hash of the run
    seed and the cloud's points, so that an object's pose does not depend on what else is in
    the batch or where."""
    import hashlib

    digest = hashlib.blake2b(np.ascontiguousarray(cloud, dtype=np.float32).tobytes(), digest_size=8,
                             key=int(seed).to_bytes(8, "little", signed=True)).digest()
    return int.from_bytes(digest, "little") & (2**63 - 1)


def _device(device: Any) -> Any:
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise UserError(f"device {device!r} is not a torch device ({exc}); use cpu, cuda or cuda:N") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise UserError(f"device {device!r}: CUDA is not available on this machine; use device='cpu'")
    return dev


def _memory_error(exc: BaseException, settings: Any, objects: int) -> BaseException:
    """A one-line UserError for an allocation that failed (the size it needed, and what to lower);
    any other error as it is."""
    import re

    text = str(exc)
    if not isinstance(exc, MemoryError) and "out of memory" not in text and "can't allocate memory" not in text:
        return exc
    found = re.search(r"allocate (?:memory: you tried to allocate )?(\d+) bytes", text)
    sized = re.search(r"allocate ([\d.]+ ?[KMGT]i?B)", text)
    need = (f" (one allocation of {int(found.group(1)) / 2**30:.1f} GiB)" if found
            else f" (one allocation of {sized.group(1)})" if sized else "")
    return UserError(f"not enough memory for K = {settings.num_candidates} candidates of {objects} object(s) at once"
                     f"{need}; lower sampling.num_candidates, or the objects per call (max_batch in Python, "
                     "data.batch_size for eval)")


class PoseEstimator:
    """6D poses of object point clouds with a trained RFM-Pose model: the one inference facade.

    Build it with :meth:`from_checkpoint`. :meth:`estimate` and :meth:`estimate_batch` take
    clouds and return NumPy arrays: ``R`` ``(3, 3)`` (object → camera), ``t`` ``(3,)`` metres,
    ``size`` ``(3,)`` when the model predicts one. :meth:`estimate_samples` takes collated
    batches of the data pipeline (``rfmpose eval``).

    Args:
        model: A :class:`~rfmpose.models.pose_model.PoseModel` (in eval mode).
        settings: How it estimates: an :class:`~rfmpose.inference.settings.InferenceSettings`,
            a mapping of some of its fields (the rest take their defaults) or None (all defaults:
            K = 50, H = 20, ρ = 0.3, ``auto`` ranking, ``mode``, ``trim``, one refinement pass).
            A ``cloud_filter`` other than None replaces the model's own everywhere the model runs.
        device: Torch device the model is moved to.
        seed: Seed of the point resampling and of the prior draws.
        info: What the checkpoint said of the model (:func:`~rfmpose.inference.checkpoints.load_pose_model`):
            ``stage``, ``path`` and the training ``num_points`` (used when ``settings.num_points`` is None).
        evaluation: Allow rankers that read ground truth (``rfmpose eval`` ablations only).
    """

    def __init__(self, model: Any, settings: Any = None, device: Any = "cpu", seed: int = 0,
                 info: Mapping[str, Any] | None = None, evaluation: bool = False) -> None:
        from rfmpose.inference.backends import make_networks
        from rfmpose.inference.pipeline import build_component, build_ranker
        from rfmpose.inference.settings import InferenceSettings

        settings = InferenceSettings.of(settings)
        info = dict(info or {})
        self.seed = int_setting("seed", seed, minimum=0)
        self.device = _device(device)
        self.model = model.to(self.device)
        if settings.cloud_filter is not None:
            self.model.cloud_filter = build_component("cloud_filter", settings.cloud_filter)
        num_points = settings.num_points or info.get("num_points") or DEFAULT_NUM_POINTS
        self.settings = settings.replace(
            num_points=num_points, cloud_filter=None,  # the model's filter is now the one to run
            ranker=build_ranker(settings.ranker, purpose=None if evaluation else "prediction"),
            aggregator=build_component("aggregator", settings.aggregator))
        self.stage, self.source = str(info.get("stage", "fm")), str(info.get("path", ""))
        self.name = f"{self.stage}: {Path(self.source).stem}" if self.source else "model"
        self.networks = make_networks(self.model, settings.backend, settings.precision, num_points=num_points)

    @property
    def ranker(self) -> Any:
        """The ranker instance the estimates use."""
        return self.settings.ranker

    @property
    def keep_ratio(self) -> float:
        """ρ."""
        return self.settings.keep_ratio

    @property
    def num_points(self) -> int:
        """Points each cloud is resampled to."""
        return int(self.settings.num_points)

    # -- construction ------------------------------------------------------------------------
    @classmethod
    def from_checkpoint(cls, path: str | Path | None = None, settings: Any = None, device: Any = "cpu",
                        seed: int = 0, evaluation: bool = False) -> "PoseEstimator":
        """An estimator from a checkpoint of ``rfmpose fit`` (any stage) or a model name.

        Args:
            path: The ``.ckpt`` file or a model name (``bundled``); None loads the bundled model.
            settings: As in the constructor, e.g. ``{"num_candidates": 30, "backend": "torch"}``.
            device: ``"cpu"``, ``"cuda"``, ``"cuda:1"``, ...
            seed: Seed of resampling and sampling.
            evaluation: Allow rankers that read ground truth.

        Raises:
            UserError: The bundled model is not installed, or the checkpoint is missing,
                unreadable, corrupt or not an rfmpose checkpoint, or a setting is invalid.
        """
        from rfmpose.inference.checkpoints import load_pose_model
        from rfmpose.inference.settings import InferenceSettings

        settings = InferenceSettings.of(settings)  # a bad setting fails before the file is read
        if path is None:
            if not DEFAULT_MODEL.is_file():
                raise UserError(
                    f"the bundled default model is missing ({DEFAULT_MODEL} is not installed in "
                    f"this copy of rfmpose); pass a checkpoint instead: "
                    f"PoseEstimator.from_checkpoint('RUN/checkpoints/last.ckpt') or "
                    f"`rfmpose predict --ckpt PATH`"
                )
            path = DEFAULT_MODEL
        dev = _device(device)
        model, info = load_pose_model(path, device=dev)
        return cls(model, settings, device=dev, seed=seed, info=info, evaluation=evaluation)

    # -- estimation ----------------------------------------------------------------------------
    def estimate(self, points: Any, category: str, return_candidates: bool = False) -> dict[str, Any]:
        """The pose of one object.

        Args:
            points: ``(N, 3)`` points, metres, camera frame, N ≥ 50, all finite.
            category: One of :data:`rfmpose.categories.CATEGORIES`.
            return_candidates: Also return the K candidates (``candidates_R (K, 3, 3)``,
                ``candidates_t (K, 3)``; PPO models add ``candidates_v_rot``,
                ``candidates_v_trans (K,)``, the critic's values).

        Returns:
            ``{"category", "R" (3, 3), "t" (3,), "inlier_fraction"}`` (+ ``"size"`` if predicted,
            + ``"confidence"``, the estimated probability that the pose is within 5° and 5 cm of the
            truth, if the model is calibrated: docs/evaluation.md, "Confidence"; + candidates).
            ``inlier_fraction`` is the share of the (resampled) points the cloud
            filter kept: far below 1, the mask covers much more than the object.

        Raises:
            InputError: A bad cloud or category.
        """
        cloud = validate_points(points, None)
        validate_category(category, None)
        out = self.estimate_batch([cloud], [category], return_candidates=return_candidates)[0]
        out.pop("index", None)
        return out

    def estimate_batch(self, points_list: Sequence[Any], categories: Sequence[str] | str,
                       return_candidates: bool = False) -> list[dict[str, Any]]:
        """Poses of many objects, batched (clouds may have different sizes).

        Args:
            points_list: ``(N_i, 3)`` clouds (or one ``(M, N, 3)`` array).
            categories: One category per cloud (or one name for all).
            return_candidates: As in :meth:`estimate`.

        Returns:
            One dict per object, in input order, as :meth:`estimate` returns plus ``"index"``.

        Raises:
            InputError: A bad cloud or category, naming the object index.
        """
        import torch

        from rfmpose.data.dataset import sample_points

        clouds, names = validate_inputs(points_list, categories)
        seeds = [object_seed(self.seed, c) for c in clouds]
        sampled = np.stack([sample_points(c, self.num_points, np.random.default_rng(s)) for c, s in zip(clouds, seeds)])
        generators = [torch.Generator().manual_seed(s) for s in seeds]
        cats = np.array([category_index(c) for c in names], dtype=np.int64)
        results: list[dict[str, Any]] = []
        step = self.settings.max_batch
        for start in range(0, len(clouds), step):
            chunk = slice(start, start + step)
            batch = {"points": torch.from_numpy(sampled[chunk]).to(self.device),
                     "category": torch.from_numpy(cats[chunk]).to(self.device)}
            out = self._forward(batch, return_candidates, generators[chunk])
            arrays = {k: v.detach().float().cpu().numpy() for k, v in out.items() if isinstance(v, torch.Tensor)}
            self._check_finite(arrays, start, clouds)
            for j in range(batch["points"].shape[0]):
                i = start + j
                item: dict[str, Any] = {"index": i, "category": names[i], "R": arrays["R"][j],
                                        "t": arrays["t"][j],
                                        "inlier_fraction": float(arrays["inlier_fraction"][j])}
                if "size" in arrays:
                    item["size"] = arrays["size"][j]
                if "confidence" in arrays:
                    item["confidence"] = float(arrays["confidence"][j])
                if return_candidates:
                    for key, value in arrays.items():
                        if key.startswith("candidates_"):
                            item[key] = value[j]
                results.append(item)
        return results

    __call__ = estimate

    @staticmethod
    def _check_finite(arrays: dict[str, np.ndarray], start: int, clouds: list[np.ndarray]) -> None:
        """Refuse to return a NaN/Inf pose as if it were one (a cloud far outside the model's range)."""
        ok = np.ones(len(arrays["R"]), bool)
        for key in ("R", "t", "size"):
            if key in arrays:
                ok &= np.isfinite(arrays[key].reshape(len(ok), -1)).all(axis=1)
        if not ok.all():
            i = start + int(np.argmin(ok))
            reach = float(np.abs(clouds[i]).max())
            raise InputError(f"object {i}: the model returned a non-finite pose for this cloud (coordinates up "
                             f"to {reach:.3g}); check that the points are metres in the camera frame")

    def estimate_samples(self, batch: Mapping[str, Any], return_candidates: bool = False,
                         generator: Any = None) -> dict[str, Any]:
        """Poses of a collated batch of object samples (``points (B, N, 3)``; the ``oracle``
        ranker also reads the ground truth), as tensors on the model's device. Without a
        ``generator``, each object's prior draws come from its own stream (:func:`object_seed`
        of the estimator's seed and its points), so a pose never depends on the batch it is in."""
        import torch

        if generator is None:
            clouds = batch["points"].detach().cpu().numpy()
            generator = [torch.Generator().manual_seed(object_seed(self.seed, c)) for c in clouds]
        moved = {k: v.to(self.device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
        try:
            return self.model.estimate(moved, self.settings, generator=generator, return_candidates=return_candidates,
                                       networks=self.networks)
        except (torch.OutOfMemoryError, RuntimeError, MemoryError) as exc:
            raise _memory_error(exc, self.settings, int(batch["points"].shape[0])) from None

    def _forward(self, batch: dict[str, Any], return_candidates: bool, generator: Any) -> dict[str, Any]:
        return self.estimate_samples(batch, return_candidates, generator)

    def __repr__(self) -> str:
        s = self.settings
        return (f"PoseEstimator(stage={self.stage!r}, source={self.source!r}, device={str(self.device)!r}, "
                f"K={s.num_candidates}, H={s.steps}, keep_ratio={s.keep_ratio}, refine={s.refine.passes}, "
                f"num_points={s.num_points}, backend={s.backend!r})")
