"""``rfmpose data synth|info``: generate the synthetic world, or count a data set's instances.

``rfmpose data synth [data.root=DIR data.world.train_scenes=N ...]`` writes the world described
by ``cfg.data.world`` under ``cfg.data.root``. ``rfmpose data info [data=nocs data.root=DIR]``
prints frames and labelled instances per split and category (from the label files alone).
"""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path
from typing import Any

from rfmpose.categories import CATEGORIES
from rfmpose.errors import UserError

ACTIONS = ("synth", "info")


def _container(x: Any) -> Any:
    from omegaconf import DictConfig, ListConfig, OmegaConf

    if isinstance(x, (DictConfig, ListConfig)):
        return OmegaConf.to_container(x, resolve=True)
    return x


def split_dirs(root: Path) -> list[Path]:
    """Split folders under ``root``: a world's train/test/test_seen/seq, or NOCS CAMERA/*, Real/*, or
    Omni6DPose SOPE/ROPE."""
    out = []
    for sub in ("train", "test", "test_seen", "seq", "CAMERA/train", "CAMERA/val", "Real/train", "Real/test",
                "SOPE", "ROPE"):
        if (root / sub).is_dir():
            out.append(root / sub)
    return out


def count_split(split: Path) -> tuple[int, Counter]:
    """Frames and labelled instances per category of a split folder."""
    from rfmpose.data.readers import read_label_data

    counts: Counter = Counter()
    labels = sorted(split.glob("*/*_label.json")) or sorted(split.glob("*/*_label.pkl"))
    if labels:
        for p in labels:
            lab = read_label_data(p)
            try:
                ids = [int(c) for c in lab["class_ids"]]
            except (KeyError, TypeError, ValueError):
                raise UserError(f"label file {p}: expected a dict whose class_ids is a list of integers "
                                f"(SPD's _label.pkl, a synthetic world's _label.json)") from None
            for c in ids:
                counts[CATEGORIES[c - 1] if 1 <= c <= len(CATEGORIES) else "other"] += 1
        return len(labels), counts
    from rfmpose.data.omni6dpose import read_meta_json

    metas = sorted(split.glob("*/*_meta.json"))
    for p in metas:
        for obj in read_meta_json(p)["objects"].values():
            name = obj.get("meta", {}).get("class_name", "other")
            counts[name if name in CATEGORIES else "other"] += 1
    return len(metas), counts


def info(root: Path, synth: bool = False) -> str:
    """The ``data info`` table of a data root; ``synth``: a root without splits or
    ``world.json`` is refused with how to build a world."""
    from rfmpose.data.synth import load_world_info, missing_world

    if not root.is_dir():
        hint = (f"; build a world there with `rfmpose data synth data.root={root}` or point data.root at "
                "an existing one") if synth else ""
        raise UserError(f"data.root={root} {'is not a folder' if root.exists() else 'does not exist'}{hint}")
    splits = split_dirs(root)
    if not splits and synth and not (root / "world.json").exists():
        raise missing_world(root)
    if not splits:
        raise UserError(f"no data splits under {root}; expected train/test/seq (synthetic world), "
                        "CAMERA/ and Real/ (NOCS) or SOPE/ROPE (Omni6DPose)")
    cols = list(CATEGORIES)
    lines = [f"data root: {root}"]
    if (root / "world.json").exists():
        w = load_world_info(root)
        params = dict(w.get("params") or {})
        lines.append(f"synthetic world v{w['version']} seed {params.get('seed')}: "
                     + ", ".join(f"{k}={v}" for k, v in params.items() if k != "seed"))
    lines.append(f"{'split':<14}{'frames':>8}" + "".join(f"{c:>8}" for c in cols)
                 + f"{'other':>8}{'total':>8}")
    for split in splits:
        frames, c = count_split(split)
        name = str(split.relative_to(root))
        lines.append(f"{name:<14}{frames:>8}" + "".join(f"{c.get(k, 0):>8}" for k in cols)
                     + f"{c.get('other', 0):>8}{sum(c.values()):>8}")
    return "\n".join(lines)


def run(cfg) -> int:
    """Entry point of ``rfmpose data``; ``cfg.data_action`` is ``synth`` or ``info``."""
    action = cfg.get("data_action") if hasattr(cfg, "get") else None
    if action not in ACTIONS:
        raise UserError(f"data action {action!r}; expected one of: {', '.join(ACTIONS)}")
    data = cfg.data
    root = Path(str(data.root))
    if action == "info":
        print(info(root, synth=data.get("name") == "synth"))
        return 0
    if data.get("name") != "synth":
        raise UserError(f"`rfmpose data synth` generates the synthetic world; data={data.get('name')} "
                        "is read from disk (use data=synth or synth_tiny)")
    from rfmpose.data.synth import generate_world

    world = dict(_container(data.get("world")) or {})
    t0 = time.perf_counter()
    generate_world(root, **world)
    dt = time.perf_counter() - t0
    size = sum(p.stat().st_size for p in root.rglob("*") if p.is_file())
    print(f"world written to {root} in {dt:.1f} s, {size / 1e6:.1f} MB on disk")
    print(info(root))
    return 0
