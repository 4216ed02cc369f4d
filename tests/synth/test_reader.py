"""The benchmark reader refuses what it cannot read, naming the file."""

import json
import shutil
from pathlib import Path

import pytest

from mcop_edge.models.data import SynthDataset
from mcop_edge.models.data.reader import DatasetError


@pytest.fixture
def bench_copy(tiny_bench, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(tiny_bench["out"], dst)
    return dst


def test_folder_without_index(tmp_path):
    with pytest.raises(DatasetError, match="no index.json"):
        SynthDataset(tmp_path)


def test_other_major_version_is_refused(bench_copy):
    index = json.loads((bench_copy / "index.json").read_text())
    index["version"] = "2.0"
    (bench_copy / "index.json").write_text(json.dumps(index))
    with pytest.raises(DatasetError, match="format version '2.0'.*regenerate"):
        SynthDataset(bench_copy)


def test_unknown_split(bench_copy):
    with pytest.raises(DatasetError, match="unknown split 'dev'"):
        SynthDataset(bench_copy, split="dev")


@pytest.mark.parametrize("name,damage,message", [
    ("labels.npz", b"not a zip", "cannot read .*labels.npz"),
    ("front.jpg", b"\xff\xd8 truncated", "cannot read image .*front.jpg"),
    ("meta.json", b"{", "meta.json is not valid JSON"),
])
def test_damaged_files_name_themselves(bench_copy, name, damage, message):
    (bench_copy / "scenes/scene_0000/frame_001/uav_2" / name).write_bytes(damage)
    ds = SynthDataset(bench_copy)
    ds.load("scene_0000", 0)  # other frames still load
    with pytest.raises(DatasetError, match=message):
        ds.load("scene_0000", 1)


def test_missing_uav_folder(bench_copy):
    shutil.rmtree(bench_copy / "scenes/scene_0001/frame_000/uav_3")
    with pytest.raises(DatasetError, match="missing .*uav_3/meta.json"):
        SynthDataset(bench_copy).load("scene_0001", 0)


def test_index_out_of_range(bench_copy):
    ds = SynthDataset(bench_copy)
    with pytest.raises(IndexError):
        ds[len(ds)]
    assert Path(ds.root) == bench_copy
