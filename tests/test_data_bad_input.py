"""Bad input: one-line errors, before heavy work, that name the episode and frame (or the keys there are)."""

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from test_data_lerobot import write_v21

from vla_adapter.cli import main
from vla_adapter.data import FeatureMap, LeRobotDataset, LeRobotWriter
from vla_adapter.data.generate import generate

EP1 = "data/chunk-000/episode_000001.parquet"


def poke(root, column, row, value):
    """Rewrites row ``row`` of ``column`` in episode 1's parquet file (schema and metadata kept)."""
    path = root / EP1
    table = pq.read_table(path)
    i = table.schema.get_field_index(column)
    values = table.column(column).to_pylist()
    values[row] = value
    table = table.set_column(i, table.schema.field(i), pa.array(values, table.schema.field(i).type))
    pq.write_table(table, path)


def one_line(exc) -> str:
    msg = str(exc.value).strip("'\"")
    assert "\n" not in msg
    return msg


@pytest.fixture
def ds_root(tmp_path):
    return write_v21(tmp_path / "ds")


@pytest.mark.parametrize("column,dim", [("action", 3), ("observation.state", 0)])
@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_names_episode_and_frame(ds_root, column, dim, bad):
    row = [float(x) for x in range(7 if column == "action" else 8)]
    row[dim] = bad
    poke(ds_root, column, 2, row)
    with pytest.raises(ValueError, match="NaN/inf at episode 1 frame 2") as e:
        LeRobotDataset(ds_root)
    assert column in one_line(e)


def test_missing_image_names_episode_and_frame(ds_root):
    poke(ds_root, "observation.images.wrist_image", 1, None)
    with pytest.raises(ValueError, match="image 'observation.images.wrist_image' is missing at episode 1 frame 1") as e:
        LeRobotDataset(ds_root)
    one_line(e)


def test_corrupt_image_names_episode_and_frame(ds_root):
    """Issue 12 #10: an image whose bytes are not an image, deep inside the data, is one line when it is met."""
    good = pq.read_table(ds_root / EP1).column("observation.images.image").to_pylist()[1]
    poke(ds_root, "observation.images.image", 1, {**good, "bytes": b"not a png"})
    ds = LeRobotDataset(ds_root)
    row = next(i for i in range(len(ds)) if ds._where(i) == "episode 1 frame 1")
    with pytest.raises(ValueError, match="observation.images.image of episode 1 frame 1 is not a readable image") as e:
        ds[row]
    one_line(e)


def test_missing_video_file(tmp_path):
    root = write_v21(tmp_path / "ds", video=True)
    (root / "videos/chunk-000/observation.images.image/episode_000001.mp4").unlink()
    with pytest.raises(FileNotFoundError, match="episode 1 frame 0") as e:
        LeRobotDataset(root)
    one_line(e)


def test_shape_differs_from_info(ds_root):
    info = json.loads((ds_root / "meta/info.json").read_text())
    info["features"]["action"]["shape"] = [6]
    (ds_root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match=r"'action' has 7 dims at episode 0 frame 0 but meta/info.json says 6") as e:
        LeRobotDataset(ds_root)
    one_line(e)


def test_image_shape_differs_from_info(ds_root):
    info = json.loads((ds_root / "meta/info.json").read_text())
    info["features"]["observation.images.image"]["shape"] = [32, 32, 3]
    (ds_root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(
        ValueError, match=r"is \[16, 16, 3\] at episode 0 frame 0 but meta/info.json says \[32, 32, 3\]"
    ):
        LeRobotDataset(ds_root)


def test_missing_feature_lists_the_keys(ds_root):
    fmap = FeatureMap(cameras={"observation.images.image": "observation.images.image"}, state="observation.joints")
    with pytest.raises(KeyError, match=r"\['observation.joints'\] not in meta/info.json; it has \[.*'action'") as e:
        LeRobotDataset(ds_root, features=fmap)
    one_line(e)


def test_writer_rejects_nan_and_wrong_shapes(tmp_path):
    feats = {"observation.state": {"dtype": "float32", "shape": [2], "names": None},
             "action": {"dtype": "float32", "shape": [1], "names": None}}  # fmt: skip
    w = LeRobotWriter(tmp_path / "w", fps=10, features=feats)
    state = np.zeros((3, 2), np.float32)
    with pytest.raises(ValueError, match="episode 0 frame 1: 'action' holds NaN/inf"):
        w.add_episode({"observation.state": state, "action": np.array([[0.0], [np.nan], [0.0]])}, "t")
    with pytest.raises(ValueError, match=r"'action' is \[3, 2\], expected \[3, \*\[1\]\]"):
        w.add_episode({"observation.state": state, "action": np.zeros((3, 2))}, "t")
    with pytest.raises(KeyError, match=r"missing features \['action'\]; it has \['observation.state'\]"):
        w.add_episode({"observation.state": state}, "t")
    assert w.num_episodes == 0 and not list((tmp_path / "w" / "data").rglob("*.parquet"))


@pytest.mark.parametrize(
    "suite,tasks,match",
    [
        ("libero_objects", None, "unknown suite 'libero_objects'; use one of"),
        ("libero_object", [3, 12], r"task ids \[12\] are not in libero_object \(it has tasks 0..9\)"),
        ("libero_spatial", None, "no scripted expert for 'libero_spatial' yet"),
        ("metaworld:pick-plce-v3", None, r"unknown Meta-World task\(s\) \['pick-plce-v3'\]; known: "),
        ("metaworld:push-v3", [1], r"task ids \[1\] are not in metaworld:push-v3"),
    ],
)
def test_unknown_suite_or_task(tmp_path, suite, tasks, match):
    with pytest.raises(ValueError, match=match):
        generate(suite, 1, tmp_path / "out", tasks=tasks, progress=False)
    assert not (tmp_path / "out").exists()  # nothing written before the check


def test_cli_reports_one_line(tmp_path, capsys):
    assert main(["generate", "--suite", "nope", "--episodes-per-task", "1", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: unknown suite 'nope'") and "\n" not in err
    assert main(["generate", "--suite", "libero_object", "--episodes-per-task", "1", "--out", "o", "--tasks", "a"]) == 2


def test_parquet_file_of_another_schema(ds_root):
    """Issue 12 #10: one episode file of another dataset (a column more) is one line naming it, before loading."""
    path = ds_root / EP1
    table = pq.read_table(path)
    pq.write_table(table.append_column("extra", pa.array([0.0] * len(table))), path)
    with pytest.raises(ValueError, match=r"episode_000001.parquet has another schema .*extra columns \['extra'\]") as e:
        LeRobotDataset(ds_root)
    one_line(e)
