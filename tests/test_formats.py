"""Specifications of gtkit.formats and gtkit.geometry: one reader per file, one plane."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from gtkit.errors import InputError
from gtkit.formats import markers as fm
from gtkit.formats import recording as fr
from gtkit.formats import table as ft
from gtkit.formats import vocab
from gtkit.geometry import fit_bending_plane

K = 4


def write_markers(path: Path, frames: dict[str, np.ndarray], *, rejected=(), drop=()) -> None:
    """A markers file of ``frames`` (name -> (K, 3) mm) and its frame table beside it.

    ``rejected`` frames are marked rejected in the frame table (their markers still written,
    as a merged or hand-edited file could have them); ``drop`` = (frame, marker) rows left out.
    """
    cols: dict[str, list] = {c: [] for c in ("frame", "t", "marker", "x", "y", "z", "status")}
    for i, (name, pts) in enumerate(frames.items()):
        for k in range(K):
            if (name, k + 1) in drop:
                continue
            cols["frame"].append(name)
            cols["t"].append(0.1 * i)
            cols["marker"].append(k + 1)
            for c, v in zip("xyz", pts[k], strict=True):
                cols[c].append(float(v))
            cols["status"].append("substituted" if k == 1 and i == 0 else "ok")
    schema = fm.schema_subset(fm.markers_schema(), list(cols))
    pq.write_table(pa.table(cols, schema=schema), path)
    names = list(frames)
    pq.write_table(
        pa.table(
            {
                "frame": names,
                "t": [0.1 * i for i in range(len(names))],
                "status": ["rejected" if f in rejected else "ok" for f in names],
                "reason": ["too_many_outliers" if f in rejected else "" for f in names],
            }
        ),
        fm.frames_path(path),
    )


def arc(kappa: float) -> np.ndarray:
    s = 1.0 + 2.0 * np.arange(K)
    x = (1 - np.cos(kappa * s)) / kappa
    y = np.sin(kappa * s) / kappa
    return np.c_[x, y, np.full(K, 300.0)]


@pytest.mark.parametrize(
    ("markers", "frames"),
    [
        ("markers.parquet", "markers.frames.parquet"),
        ("m.pq", "m.frames.pq"),
        ("run/markers", "run/markers.frames.parquet"),
    ],
)
def test_frames_table_path_rule(markers, frames):
    assert fm.frames_path(markers) == Path(frames)


def test_markers_with_any_suffix_read_their_own_frame_table(tmp_path):
    """The reproduced bug: ``read_markers("m.pq")`` read m.pq as its own frame table."""
    frames = {"000000": arc(0.02), "000001": arc(0.03), "000002": arc(0.04)}
    path = tmp_path / "m.pq"
    write_markers(path, frames, rejected=("000001",))
    table = fm.read_markers(path)
    assert table.frames.tolist() == list(frames)
    assert table.rejected.tolist() == [False, True, False]
    assert table.n_rejected == 1 and table.rejected_reasons == {"too_many_outliers": 1}
    np.testing.assert_array_equal(table.points[2], frames["000002"])
    assert table.substituted[0].tolist() == [False, True, False, False]
    # the dataset's view: rejected frames left out
    kept = table.select(~table.rejected)
    assert kept.frames.tolist() == ["000000", "000002"]
    # a file without the source column has no one-view markers
    assert not table.one_view.any() and kept.one_view.shape == (2, K)


def test_one_view_markers_are_read_from_the_source_column(tmp_path):
    path = tmp_path / "markers.parquet"
    write_markers(path, {"a": arc(0.02), "b": arc(0.03)})
    t = pq.read_table(path)
    source = [
        "one_view" if (f, m) == ("b", 3) else "measured"
        for f, m in zip(t.column("frame").to_pylist(), t.column("marker").to_pylist(), strict=True)
    ]
    pq.write_table(t.append_column("source", pa.array(source)), path)
    table = fm.read_markers(path)
    assert table.one_view.tolist() == [[False] * K, [False, False, True, False]]
    assert not table.substituted[1].any()


def test_incomplete_frames_are_dropped_kept_or_refused_as_asked(tmp_path):
    frames = {"a": arc(0.02), "b": arc(0.03)}
    path = tmp_path / "markers.parquet"
    write_markers(path, frames, drop={("b", 3)})
    dropped = fm.read_markers(path, incomplete="drop")
    assert dropped.frames.tolist() == ["a"] and dropped.n_incomplete == 1
    kept = fm.read_markers(path, incomplete="keep")
    assert kept.frames.tolist() == ["a", "b"]
    assert kept.present[1].tolist() == [True, True, False, True]
    assert np.isnan(kept.points[1, 2]).all()
    with pytest.raises(InputError, match=r"markers\.parquet: frame b has a missing"):
        fm.read_markers(path, incomplete="raise")


def test_a_marker_listed_twice_is_refused_naming_the_frame(tmp_path):
    path = tmp_path / "markers.parquet"
    write_markers(path, {"a": arc(0.02)})
    t = pq.read_table(path)
    pq.write_table(pa.concat_tables([t, t.slice(0, 1)]), path)
    with pytest.raises(InputError, match=r"frame a lists marker 1 twice"):
        fm.read_markers(path)


def test_inspector_and_dataset_read_markers_through_the_one_reader():
    from gtkit.dataset import builder
    from gtkit.inspection import frames, rerun_log

    assert builder.read_markers is fm.read_markers
    assert frames.read_markers is fm.read_markers
    assert rerun_log.read_markers is fm.read_markers
    assert not hasattr(builder, "MarkerFrames")


def test_feature_columns_have_one_order_whatever_the_table_order():
    names = ["t", "dl_ch2_p1", "dl_ch1_p10", "dl_ch1_p2", "x_2", "y_1", "x_1", "y_2"]
    assert ft.feature_columns(names) == ["dl_ch1_p2", "dl_ch1_p10", "dl_ch2_p1"]
    assert ft.target_columns(names) == ["x_1", "x_2", "y_1", "y_2"]
    from gtkit.dataset import builder

    assert builder.feature_columns(["dl_ch2_p1", "dl_ch1_p1"]) == ["dl_ch1_p1", "dl_ch2_p1"]


def test_timestamps_round_trip(tmp_path):
    p = fr.write_timestamps(tmp_path / "timestamps.csv", ["000000", "000001"], [0.0, 0.0667])
    assert p.read_text() == "frame,t\n000000,0.000000\n000001,0.066700\n"
    assert fr.read_timestamps(p) == {"000000": 0.0, "000001": 0.0667}


def test_discover_runs_needs_run_json(tmp_path):
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "run.json").write_text('{"experiment": "freespace", "split": "train"}')
    (tmp_path / "a").mkdir()  # no run.json: not a run
    assert fr.discover_runs(tmp_path) == [tmp_path / "b"]
    with pytest.raises(InputError, match="no run folders"):
        fr.discover_runs(tmp_path / "a")
    with pytest.raises(InputError, match="recording folder not found"):
        fr.discover_runs(tmp_path / "nope")


def test_the_experiment_list_is_declared_once():
    from gtkit.evaluation import metrics
    from gtkit.sim import family, protocol

    assert protocol.EXPERIMENTS is vocab.EXPERIMENTS
    assert family.PLACEMENTS is vocab.PLACEMENTS
    assert metrics.PLACEMENTS is vocab.PLACEMENTS
    assert vocab.EXPERIMENTS == (vocab.FREESPACE, *vocab.PLACEMENTS)


def test_inspector_plane_and_table_plane_agree(tmp_path):
    """The inspector's 3-D plane and the training table's ``plane = true`` coordinates come
    from one fit: same normal (away from the camera), same in-plane axes."""
    from gtkit.inspection import inspector

    rng = np.random.default_rng(3)
    R = np.linalg.qr(rng.standard_normal((3, 3)))[0]
    frames = {}
    for i, kappa in enumerate((0.02, 0.035, 0.05, -0.03)):
        bench = np.c_[arc(kappa)[:, :2], np.zeros(K)]
        frames[f"{i:06d}"] = bench @ R.T + np.array([5.0, -3.0, 300.0])
    path = tmp_path / "markers.parquet"
    write_markers(path, frames)
    res = inspector.inspect_markers(path, out_dir=tmp_path / "inspect", show=False)
    pts = np.vstack(list(frames.values()))
    table_plane = fit_bending_plane(pts)  # what gtkit.dataset fits over a run's markers
    np.testing.assert_allclose(res.plane.normal, table_plane.normal, atol=1e-12)
    np.testing.assert_allclose(res.plane.axes, table_plane.axes, atol=1e-12)
    assert res.plane.normal[2] > 0
    # the plane is the bench plane: the normal is R's third column up to sign
    assert abs(abs(res.plane.normal @ R[:, 2]) - 1) < 1e-9


def test_a_straight_line_has_no_plane_in_either_user():
    line = np.c_[np.arange(5.0), np.zeros(5), np.full(5, 300.0)]
    with pytest.raises(InputError, match="collinear"):
        fit_bending_plane(line)
