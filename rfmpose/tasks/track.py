"""``rfmpose track --seq PATH [--intrinsics K] [ckpt=CKPT] [overrides]``: follow every instance of a sequence.

PATH is a REAL275-layout scene folder (``NNNN_depth.png``, ``_mask.png``, ``_meta.txt``, and
``_label.json`` / ``_label.pkl`` when there is ground truth), a synthetic world's sequence (``<world>/seq/scene_N``,
the same layout) or a recording of your own without label files (the meta file names each mask
id's category: ``inst_id class_id name`` lines); :class:`rfmpose.data.sequences.FrameSource`
reads all three. A BOP scene folder (``scene_camera.json``, ``scene_gt.json``, ``depth/``,
``mask_visib/``) is read with ``data=bop data.objects=MAP`` (:func:`rfmpose.data.sequences.open_sequence`).
Labels are used only for scoring. The camera is ``--intrinsics`` (``fx,fy,cx,cy``
or a file), else the folder's ``intrinsics.json`` / ``intrinsics.txt``, else the kind's (REAL275's).
CKPT is any checkpoint of ``rfmpose fit`` or a model name (default: the bundled model). Writes
into ``cfg.run_dir``, as one transaction when the run completes: ``track.jsonl`` (one line per
frame and instance, streamed into a hidden staging file beside it), ``summary.json`` (with the
frame rates) and ``config.yaml``; a run that stops early leaves the folder as it was. Prints the
summary table.

Settings (``configs/config.yaml``, ``track:``): ``init`` (``auto``: ``gt_noise`` with label
files, ``detect`` without | ``gt_noise`` | ``detect``),
``start_time`` (t0), ``num_candidates`` (K of a tracked frame), ``steps`` (H' of a tracked
frame; null: ``round((1 − t0)·sampling.steps)``), ``num_points`` (points of a tracked instance,
a random subset of ``data.num_points``; null: all), ``turns`` (of a tracked mug's candidates, how
many start from its pose turned about its axis), ``min_points`` (an instance with fewer valid
points counts as absent), ``min_pixels`` (mask pixels, CAPTRA's 50), ``rot_noise_deg`` /
``trans_noise_cm`` (the ``gt_noise`` perturbation), ``workers`` (processes reading the next
frames while the networks run), ``device``. A full single-frame estimate
(``init=detect``) uses ``sampling.num_candidates`` / ``sampling.steps``; ``sampling.keep_ratio``,
``ranker`` and ``aggregator`` apply to both.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from rfmpose.errors import UserError



def _source_and_settings(cfg) -> tuple[Any, Any, Path]:
    """The frame source, the tracking settings and the sequence path of a config.

    Raises:
        UserError: No / missing / empty sequence folder, bad intrinsics or bad ``track`` settings.
    """
    from rfmpose.data.sequences import open_sequence
    from rfmpose.tracking import settings_from_config

    seq = cfg.track.get("seq")
    if seq is None or str(seq).strip() == "":
        raise UserError("no sequence given: use `rfmpose track --seq PATH` with PATH a scene folder "
                        "(NNNN_depth.png, _mask.png, _meta.txt, and _label.json or _label.pkl where there is ground truth)")
    seq_path = Path(str(seq)).expanduser()
    if not seq_path.exists():
        raise UserError(f"sequence folder {seq_path} does not exist")
    if not seq_path.is_dir():
        raise UserError(f"sequence {seq_path} is not a folder; expected a scene folder of NNNN_* frames")
    intrinsics = cfg.track.get("intrinsics")
    if intrinsics is not None:
        from rfmpose.data.camera import parse_intrinsics

        intrinsics = parse_intrinsics(str(intrinsics))
    from rfmpose.config import int_setting

    counts = {key: int_setting(f"track.{key}", cfg.track.get(key), minimum=0) for key in ("min_pixels", "min_points")}
    source = open_sequence(seq_path, num_points=int_setting("data.num_points", cfg.data.num_points), **counts,
                           seed=int(cfg.get("seed", 0)), intrinsics=intrinsics,
                           objects=cfg.data.get("objects"), models=cfg.data.get("models"))  # a BOP scene's map
    try:
        settings = settings_from_config(cfg, labelled=source.labelled)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    return source, settings, seq_path


def check(cfg) -> None:
    """Refuse a bad sequence, camera, setting or checkpoint before the run folder gets anything."""
    from rfmpose.inference.checkpoints import read_checkpoint
    from rfmpose.inference.loading import BASELINE_PREFIX
    from rfmpose.inference.named_models import checkpoint_path

    _source_and_settings(cfg)
    ckpt = str(cfg.get("ckpt") or "bundled")
    if ckpt.startswith(BASELINE_PREFIX):
        raise UserError(f"ckpt={ckpt}: tracking needs a trained model (one that samples from a given pose), "
                        "not a baseline; use ckpt=bundled or a checkpoint of rfmpose fit")
    read_checkpoint(checkpoint_path(ckpt))


def run(cfg) -> int:
    """Track every instance of ``cfg.track.seq`` with ``cfg.ckpt``; returns 0.

    Raises:
        UserError: No / missing / empty sequence folder, no or a bad checkpoint, a baseline
            instead of a trained model, or bad ``track`` settings.
    """
    from rfmpose.config import int_setting
    from rfmpose.inference.loading import load_estimator
    from rfmpose.rundir import config_text
    from rfmpose.tracking import SUMMARY_FILE, TRACK_FILE, format_summary, track_sequence

    source, settings, seq_path = _source_and_settings(cfg)
    workers = int_setting("track.workers", cfg.track.get("workers", 0), minimum=0)
    device = str(cfg.track.get("device") or "cpu")
    estimator = load_estimator(cfg.get("ckpt") or "bundled", device=device, cfg=cfg)
    model = getattr(estimator, "model", None)
    if model is None or not hasattr(model, "sample"):
        raise UserError(f"ckpt={cfg.get('ckpt')}: tracking needs a trained stage=fm or stage=ppo "
                        "checkpoint (a model that samples from a given pose), not a baseline")
    run_dir = Path(str(cfg.run_dir))
    info = {"sequence": str(seq_path), "checkpoint": str(cfg.get("ckpt") or "bundled"), "labelled": source.labelled,
            "model": getattr(estimator, "name", None),
            "settings": settings.as_dict()}
    callback = track_sequence(model, source, run_dir, settings, device=device, info=info,
                              networks=getattr(estimator, "networks", None), progress=True,
                              files={"config.yaml": config_text(cfg)},
                              workers=workers)
    print(format_summary(callback.summary, title=f"tracking {seq_path.name} ({info['model']}, init={settings.init})"))
    if source.skipped:
        print(f"{source.skipped} instance-frames had fewer than {int(cfg.track.min_points)} points (counted absent)")
    print(f"wrote {run_dir / TRACK_FILE} and {run_dir / SUMMARY_FILE}")
    return 0
