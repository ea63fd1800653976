"""No stale ground truth: the crop cache follows edited frames, a missing world is never made up
by a task that reads data, and worlds and files this code cannot read are one-line errors."""

from __future__ import annotations

import json
import os
import re
import shutil

import numpy as np
import pytest
from PIL import Image

from rfmpose.cli import main
from rfmpose.errors import UserError

FRAME = "synth/test/scene_1/0000"


@pytest.fixture
def world(tiny_world, tmp_path):
    """A private copy of the tiny world (without its crop cache), free to edit."""
    root = tmp_path / "world"
    shutil.copytree(tiny_world, root, ignore=shutil.ignore_patterns("cache"))
    return root


def _eval(root, run_dir, capsys):
    """``rfmpose eval`` of the centroid baseline on ``root``: records by (frame, instance), stderr."""
    code = main(["eval", "ckpt=baseline:centroid", "data=synth_tiny", f"data.root={root}",
                 f"run_dir={run_dir}", "eval.map=false"])
    err = capsys.readouterr().err
    assert code == 0, err
    lines = (run_dir / "predictions.jsonl").read_text().splitlines()
    return {(r["frame_id"], r["instance_id"]): r for r in map(json.loads, lines)}, err


def _scored_instance(records, label):
    """Index in ``label`` of the first instance of frame 0000 that eval scored."""
    return next(j for j, i in enumerate(label["instance_ids"]) if (FRAME, int(i)) in records)


def test_a_label_edited_in_place_with_its_mtime_restored_is_read_again(world, tmp_path, capsys):
    first, _ = _eval(world, tmp_path / "a", capsys)
    path = world / "test" / "scene_1" / "0000_label.json"
    raw, st = path.read_text(), path.stat()
    label = json.loads(raw)
    j = _scored_instance(first, label)
    old = np.asarray(label["translations"], np.float64)
    x = json.dumps(label["translations"][j][0])
    at = raw.index(x, raw.index('"translations"'))  # that entry, not the same number in "poses"
    dot = x.index(".") + 1  # change the first decimal: x moves by 0.1 m, the file keeps its size
    y = x[:dot] + str((int(x[dot]) + 1) % 10) + x[dot + 1:]
    new = old.copy()
    new[j, 0] = float(y)
    path.write_text(raw[:at] + y + raw[at + len(x):])
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert (path.stat().st_size, path.stat().st_mtime_ns) == (st.st_size, st.st_mtime_ns)

    second, err = _eval(world, tmp_path / "b", capsys)
    key = (FRAME, int(label["instance_ids"][j]))
    assert first[key]["t_gt"] == pytest.approx(old[j].tolist(), abs=1e-6)
    assert second[key]["t_gt"] == pytest.approx(new[j].tolist(), abs=1e-6)
    assert second[key]["trans_err_cm"] != pytest.approx(first[key]["trans_err_cm"])
    assert set(second) == set(first)
    assert all(second[k] == first[k] for k in first if k != key)
    assert "(cache crops_" not in err  # re-cropped, not served from the first cache

    _, err = _eval(world, tmp_path / "c", capsys)
    assert "(cache crops_" in err  # nothing changed since: the cache still serves


def _skipped(err):
    """The skipped-instance count of the test split's summary line in ``err``."""
    return int(re.search(r"test: \d+ objects from \d+ frames; skipped (\d+) instances", err).group(1))


def test_an_instance_erased_from_a_mask_is_gone(world, tmp_path, capsys):
    first, err = _eval(world, tmp_path / "a", capsys)
    skipped = _skipped(err)
    prefix = world / "test" / "scene_1" / "0000"
    label = json.loads(prefix.with_name("0000_label.json").read_text())
    inst = int(label["instance_ids"][_scored_instance(first, label)])
    mask = np.array(Image.open(f"{prefix}_mask.png"))
    assert (mask == inst).sum() >= 50
    mask[mask == inst] = 255
    Image.fromarray(mask).save(f"{prefix}_mask.png")

    second, err = _eval(world, tmp_path / "b", capsys)
    assert (FRAME, inst) in first and (FRAME, inst) not in second
    assert set(second) == set(first) - {(FRAME, inst)}
    assert _skipped(err) == skipped + 1  # its label is still there: counted as too small


@pytest.mark.parametrize("extra", [[], ["data=synth_tiny"]], ids=["default", "synth_tiny"])
def test_eval_on_a_mistyped_root_is_a_one_line_error_and_creates_nothing(extra, tmp_path, capsys):
    root = tmp_path / "mistyped"
    code = main(["eval", *extra, f"data.root={root}", "ckpt=baseline:centroid",
                 f"run_dir={tmp_path / 'run'}"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    assert err.startswith(f"rfmpose eval: error: no synthetic world at {root} ")
    assert f"`rfmpose data synth data.root={root}`" in err
    assert not root.exists() and not list(tmp_path.glob(".mistyped*"))
    assert not (tmp_path / "run" / "metrics.json").exists()


def test_data_info_on_a_mistyped_root_is_a_one_line_error(tmp_path, capsys):
    root = tmp_path / "mistyped"
    assert main(["data", "info", f"data.root={root}"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert f"data.root={root} does not exist" in err and f"rfmpose data synth data.root={root}" in err
    assert not root.exists()


def _set_version(root, version):
    info = json.loads((root / "world.json").read_text())
    if version is None:
        del info["version"]
    else:
        info["version"] = version
    (root / "world.json").write_text(json.dumps(info))


def test_a_world_of_an_unknown_version_is_refused_by_eval_and_data_info(world, tmp_path, capsys):
    _set_version(world, 999)
    code = main(["eval", "ckpt=baseline:centroid", "data=synth_tiny", f"data.root={world}",
                 f"run_dir={tmp_path / 'run'}"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    assert f"{world / 'world.json'} has version 999; expected version 1" in err
    assert not (tmp_path / "run" / "metrics.json").exists()
    assert main(["data", "info", f"data.root={world}"]) == 2
    assert "has version 999; expected version 1" in capsys.readouterr().err


@pytest.mark.parametrize("version, got", [(999, "version 999"), (0, "version 0"), (None, "no version"),
                                          ("1", "version '1'"), (1.0, "version 1.0"), (True, "version True")])
def test_load_world_info_accepts_only_its_own_version(version, got, tmp_path):
    from rfmpose.data.synth import WORLD_VERSION, load_world_info

    (tmp_path / "world.json").write_text(json.dumps({"version": WORLD_VERSION, "params": {}}))
    assert load_world_info(tmp_path)["version"] == WORLD_VERSION
    _set_version(tmp_path, version)
    with pytest.raises(UserError, match=f"world.json has {got}; expected version {WORLD_VERSION}"):
        load_world_info(tmp_path)


def test_a_world_json_that_is_not_utf8_or_json_is_a_one_line_error(tmp_path):
    from rfmpose.data.synth import load_world_info

    for content in (b'{"version": "caf\xe9"}', b"{not json"):
        (tmp_path / "world.json").write_bytes(content)
        with pytest.raises(UserError, match="corrupt .*world.json") as exc:
            load_world_info(tmp_path)
        assert "\n" not in str(exc.value)


def test_undecodable_meta_label_mug_meta_and_omni_meta_name_the_file(tmp_path):
    from rfmpose.data.omni6dpose import read_meta_json
    from rfmpose.data.readers import load_mug_meta, read_label, read_meta

    meta = tmp_path / "0000_meta.txt"
    meta.write_bytes("1 6 mug_café\n".encode("latin-1"))
    py2_pickle = b"\x80\x02U\x02\xff\xfeq\x00."  # a Python 2 byte string: not ASCII
    (tmp_path / "0000_label.pkl").write_bytes(py2_pickle)
    (tmp_path / "mug_meta.pkl").write_bytes(py2_pickle)
    (tmp_path / "0000_meta.json").write_bytes('{"objects": "café"}'.encode("latin-1"))
    cases = [(read_meta, meta, r"meta file .*0000_meta.txt is not UTF-8 text \(byte 0xe9 at offset 11\)"),
             (read_label, tmp_path / "0000_label.pkl", r"cannot read label file .*0000_label.pkl: UnicodeDecodeError"),
             (load_mug_meta, tmp_path / "mug_meta.pkl", r"cannot read mug meta file .*mug_meta.pkl: UnicodeDecodeError"),
             (read_meta_json, tmp_path / "0000_meta.json", r"corrupt Omni6DPose meta file .*0000_meta.json")]
    for reader, path, message in cases:
        with pytest.raises(UserError, match=message) as exc:
            reader(path)
        assert str(path) in str(exc.value) and "\n" not in str(exc.value)
    meta.write_bytes("\ufeff1 6 mug_a\n".encode("utf-8"))  # a BOM is not part of the first id
    assert read_meta(meta) == [(1, 6, "mug_a")]


def test_cache_key_follows_contents_mtimes_and_sizes_and_not_the_folder_spelling(world, monkeypatch):
    from rfmpose.data.crops import settings_hash
    from rfmpose.data.frames import list_frames

    split = world / "test"
    frames = list_frames(split)
    key = settings_hash(split, frames, {})
    monkeypatch.chdir(world)
    assert settings_hash(split.relative_to(world), list_frames("test"), {}) == key
    label = f"{frames[0]}_label.json"
    st = os.stat(label)
    raw = open(label, "rb").read()
    open(label, "wb").write(raw[:-2] + bytes([raw[-2] ^ 1]) + raw[-1:])
    os.utime(label, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert settings_hash(split, frames, {}) != key  # same size and mtime: the content counts
    open(label, "wb").write(raw)
    os.utime(label, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert settings_hash(split, frames, {}) == key
    os.utime(f"{frames[0]}_depth.png", ns=(st.st_atime_ns, st.st_mtime_ns + 1))
    assert settings_hash(split, frames, {}) != key  # an image counts by mtime and size
