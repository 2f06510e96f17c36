"""Release export / import: FORMATS.md fields, the round trip, bad input, atomicity."""

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from egopressure.io.frames import SequenceFrames
from egopressure.io.release import ExportConfig, ReleaseFormatError
from egopressure.io.release_import import import_release_sequence, open_release_sequence, read_imported_mask
from egopressure.io.release_schema import (
    ANNOTATION_FIELDS,
    PRESSURE_FIELDS,
    read_shape_annotation,
    shard_name,
)
from egopressure.io.store import Workspace
from egopressure.rig.camera import CAMERA_TOKENS, EGO_TOKEN
from egopressure.rig.pad import counts_to_kpa
from egopressure.stages.contract import StageRef
from egopressure.stages.export import read_export_manifest, run_export

SEQ = "p_001_index_press_high_right"


def refs(store, stages=("ingest", "sync", "tracking", "shape")):
    return {s: StageRef.of(store, s) for s in stages}


@pytest.fixture(scope="module")
def annotated(sim_session_dir):
    """The tiny simulated session's gesture sequence with a ground-truth `shape` stage."""
    from egopressure.synth.gt_store import build_groundtruth_workspace

    ws_dir = sim_session_dir.parent / "gt-workspace"
    build_groundtruth_workspace(sim_session_dir, ws_dir, sequences=[SEQ])
    return Workspace(ws_dir)


@pytest.fixture(scope="module")
def exported(annotated, tmp_path_factory):
    root = tmp_path_factory.mktemp("release")
    store = annotated.sequence(SEQ)
    r = refs(store)
    res = run_export(store, r["ingest"], r["sync"], r["tracking"], None, r["shape"], ExportConfig(release_dir=str(root), row_group_frames=3))
    assert res.summary["release_root"] == str(root / store.session)  # the session's own release root
    return root / store.session, res


def _data(root, name):
    return root / "data" / "p_001" / SEQ / name


def test_export_fields_match_formats(annotated, exported):
    root, res = exported
    store = annotated.sequence(SEQ)
    assert res.computed and res.summary["sequence"] == SEQ
    cfg = json.loads((root / "configs" / "p_001" / f"{SEQ}.json").read_text())
    assert sorted(cfg["camera_calibrations"]) == [str(i) for i in range(8)]
    assert "ModelViewMatrix" not in cfg["camera_calibrations"]["0"]  # the ego camera is tracked per frame
    block = cfg["participant"]
    assert {"id", "age", "height", "weight", "gender", "hand_side", "exposure", "light_tubes",
            "sequence_name"} <= set(block) and block["sequence_name"] == SEQ and block["hand_side"] == "right"
    for t in CAMERA_TOKENS:
        assert (root / "configs" / "p_001" / f"{SEQ}_k4a" / f"cam-{t}.k4a_calibration.json").is_file()
    r = refs(store)
    with SequenceFrames(r["ingest"], r["sync"], r["tracking"]) as fr:
        T = len(fr)
        calib = fr.calibration
        # ModelViewMatrix is world -> colour in millimetres
        mv = np.array(cfg["camera_calibrations"]["3"]["ModelViewMatrix"])
        np.testing.assert_allclose(mv[:3, 3], calib["3"].T * 1000.0, rtol=1e-12)
        ann = pq.read_table(_data(root, "annotation.parquet"))
        assert ann.column("frame").to_pylist() == list(range(1, T + 1))
        assert ann.schema.field("vertices").type == pa.list_(pa.float32())
        for k, shape in {**ANNOTATION_FIELDS, "ego_R": (3, 3), "ego_T": (3,)}.items():
            lengths = {len(v) for v in ann.column(k).to_pylist()}
            assert lengths == {int(np.prod(shape))}, k
        ego_R = np.array(ann.column("ego_R").to_pylist(), np.float32).reshape(T, 3, 3)
        np.testing.assert_array_equal(ego_R, fr.ego_R.astype(np.float32))
        # pressure.parquet: counts, kPa via the 1.25 mm pitch, UV map x range[1] = counts
        pres = pq.read_table(_data(root, "pressure.parquet"))
        assert pres.column("frame").to_pylist()[0] == 1
        for k, shape in PRESSURE_FIELDS.items():
            assert {len(v) for v in pres.column(k).to_pylist()} == {int(np.prod(shape))}, k
        force = np.array(pres.column("force").to_pylist(), np.float32).reshape(-1, 105, 185)
        frames = np.array(pres.column("frame").to_pylist()) - 1
        np.testing.assert_array_equal(counts_to_kpa(force), fr.pressure_kpa()[frames])
        shape_ann = read_shape_annotation(r["shape"].path)
        pmap = np.array(pres.column("pressure_map").to_pylist(), np.float32).reshape(-1, 224, 224)
        prange = np.array(pres.column("pressure_map_range").to_pylist(), np.float32)
        t_hi = int(np.argmax(prange[:, 1]))
        assert prange[t_hi, 1] > 0 and prange[t_hi, 0] <= prange[t_hi, 1]
        np.testing.assert_allclose(pmap[t_hi] * prange[t_hi, 1], shape_ann.uv_pressure_counts(frames[t_hi]),
                                   rtol=1e-6, atol=1e-4)
        # per camera: a row per recorded timeline frame, JPEG bytes unchanged, depth uint16 mm PNG
        for t in CAMERA_TOKENS:
            col = pq.read_table(_data(root, shard_name(t, "color")))
            want = [i + 1 for i in range(T) if fr.has(i, t)]
            assert col.column("frame").to_pylist() == want
            assert col.schema.field("image").type == pa.struct([("bytes", pa.binary()), ("path", pa.string())])
            first = want[0] - 1
            assert col.column("image")[0]["bytes"].as_py() == fr.color_jpeg(first, t)
            dep = pq.read_table(_data(root, shard_name(t, "depth")))
            img = cv2.imdecode(np.frombuffer(dep.column("depth")[0]["bytes"].as_py(), np.uint8), cv2.IMREAD_UNCHANGED)
            assert img.dtype == np.uint16 and img.shape == (calib[t].depth.height, calib[t].depth.width)
            np.testing.assert_array_equal(img, fr.depth(first, t))
            valid = img[img > 0]
            assert 150 < np.median(valid) < 3000  # millimetres
            masks = pq.read_table(_data(root, shard_name(t, "mask")))
            m = cv2.imdecode(np.frombuffer(masks.column("mask")[0]["bytes"].as_py(), np.uint8), cv2.IMREAD_UNCHANGED)
            assert m.shape == (calib[t].color.height, calib[t].color.width) and set(np.unique(m)) <= {0, 255}
        # row groups are small (random access)
        md = pq.ParquetFile(_data(root, shard_name("1", "color"))).metadata
        assert md.num_row_groups >= 2 and md.row_group(0).num_rows == 3
        rel = open_release_sequence(root, SEQ)
        last = want[-1]
        assert rel.image(t, "color", last) == fr.color_jpeg(last - 1, t)  # random access by frame
        assert rel.image(t, "color", T + 5) is None
    # the manifest is in the stage file
    man = read_export_manifest(store)
    assert f"data/p_001/{SEQ}/annotation.parquet" in man["files"] and len(man["files"]) == 8 * 3 + 2 + 8 + 1


def test_rendered_masks_cover_the_hand(annotated, exported, sim_session_dir):
    """Masks come from the annotated mesh (no init stage given): they contain
    the simulator's true hand mask (which the forearm sleeve may cut, notably
    in the head-mounted view) and match it closely in the static views."""
    from egopressure.synth.groundtruth import load_groundtruth

    root, _ = exported
    gt = load_groundtruth(sim_session_dir, SEQ)
    store = annotated.sequence(SEQ)
    r = refs(store)
    with SequenceFrames(r["ingest"], r["sync"], r["tracking"]) as fr:
        for token in CAMERA_TOKENS:
            masks = pq.read_table(_data(root, shard_name(token, "mask")))
            recall, iou = [], []
            for frame, m in zip(masks.column("frame").to_pylist(), masks.column("mask").to_pylist()):
                mine = cv2.imdecode(np.frombuffer(m["bytes"], np.uint8), cv2.IMREAD_UNCHANGED) > 0
                true = gt.cameras[token].mask(fr.file_index(frame - 1, token))
                recall.append((mine & true).sum() / max(true.sum(), 1))
                iou.append((mine & true).sum() / max((mine | true).sum(), 1))
            assert np.median(recall) > 0.95, token
            if token != EGO_TOKEN:
                assert np.median(iou) > 0.65, token


def test_round_trip_identical_arrays(annotated, exported, tmp_path):
    root, _ = exported
    store = annotated.sequence(SEQ)
    ws2 = Workspace(tmp_path / "imported")
    res = import_release_sequence(root, SEQ, ws2)
    assert set(res) == {"ingest", "sync", "tracking", "shape"} and all(r.computed for r in res.values())
    again = import_release_sequence(root, SEQ, ws2)
    assert not any(r.computed for r in again.values())  # content-keyed: nothing to do
    a, b = refs(store), {k: v.ref for k, v in res.items()}
    with SequenceFrames(a["ingest"], a["sync"], a["tracking"]) as fa, \
            SequenceFrames(b["ingest"], b["sync"], b["tracking"]) as fb:
        assert len(fa) == len(fb)
        for t in range(len(fa)):
            for c in CAMERA_TOKENS:
                assert fa.has(t, c) == fb.has(t, c)
                if fa.has(t, c):
                    assert fa.color_jpeg(t, c) == fb.color_jpeg(t, c)
                    np.testing.assert_array_equal(fa.depth(t, c), fb.depth(t, c))
        np.testing.assert_array_equal(fa.pressure_counts(), fb.pressure_counts())
        np.testing.assert_array_equal(fa.pressure_kpa(), fb.pressure_kpa())
        np.testing.assert_array_equal(fa.ego_R.astype(np.float32), fb.ego_R)
        np.testing.assert_array_equal(fa.ego_T.astype(np.float32), fb.ego_T)
        for c in CAMERA_TOKENS:  # calibration incl. the k4a depth intrinsics
            ca, cb = fa.calibration[c], fb.calibration[c]
            assert ca.color == cb.color and ca.serial == cb.serial
            np.testing.assert_allclose(ca.depth.K, cb.depth.K, rtol=1e-12)
            np.testing.assert_allclose(ca.depth.dist, cb.depth.dist, rtol=1e-12, atol=1e-15)
            np.testing.assert_allclose(ca.depth_to_color, cb.depth_to_color, rtol=1e-12, atol=1e-15)
        # depth -> colour registration with the k4a calibration gives the same image
        t = next(t for t in range(len(fa)) if fa.has(t, "4"))
        np.testing.assert_allclose(fa.depth_in_color(t, "4"), fb.depth_in_color(t, "4"), atol=1e-6)
    sa, sb = read_shape_annotation(a["shape"].path), read_shape_annotation(b["shape"].path)
    np.testing.assert_array_equal(sa.has_annotation, sb.has_annotation)
    assert sb.hand_side == sa.hand_side == "right" and sb.attrs["annotation_source"] == "release"
    for k in list(ANNOTATION_FIELDS) + ["pressure_map", "pressure_map_range"]:
        want = getattr(sa, k)
        want = want if want.dtype == bool else want.astype(np.float32)
        np.testing.assert_array_equal(getattr(sb, k).astype(want.dtype), want, err_msg=k)
    # masks travel into the imported ingest
    with store.open("ingest"):
        pass
    import h5py

    with h5py.File(b["ingest"].path, "r") as f:
        m = read_imported_mask(f, "2", 0)
        assert m is not None and m.dtype == bool and m.any()
    # export of the imported store reproduces the release's shards
    root2 = tmp_path / "release2"
    r2 = refs(ws2.sequence(SEQ))
    res2 = run_export(ws2.sequence(SEQ), r2["ingest"], r2["sync"], r2["tracking"], None, r2["shape"],
                      ExportConfig(release_dir=str(root2)))
    root2 = Path(res2.summary["release_root"])
    for name in ["annotation.parquet", "pressure.parquet"] + [shard_name(t, k) for t in CAMERA_TOKENS
                                                                 for k in ("color", "depth", "mask")]:
        assert pq.read_table(_data(root, name)).equals(pq.read_table(root2 / "data" / "p_001" / SEQ / name)), name


def _copy(root, tmp_path):
    dst = tmp_path / "rel"
    shutil.copytree(root, dst)
    return dst


def _rewrite(path, fn):
    tab = pq.read_table(path)
    pq.write_table(fn(tab), path)


def test_missing_shard_is_named(exported, tmp_path):
    root = _copy(exported[0], tmp_path)
    _data(root, "cam-2.depth.parquet").unlink()
    with pytest.raises(ReleaseFormatError, match=r"cam-2\.depth\.parquet: shard missing"):
        open_release_sequence(root, SEQ)


def test_wrong_length_names_shard_column_frame(exported, tmp_path):
    root = _copy(exported[0], tmp_path)
    path = _data(root, "pressure.parquet")

    def shorten(tab):
        rows = tab.to_pylist()
        rows[2]["force"] = rows[2]["force"][:-1]
        return pa.Table.from_pylist(rows, schema=tab.schema)

    _rewrite(path, shorten)
    frame = pq.read_table(path).column("frame")[2].as_py()
    with pytest.raises(ReleaseFormatError, match=rf"pressure\.parquet: column 'force', frame {frame}: 19424 values, "
                                                 r"expected 19425 \(105 x 185\)"):
        open_release_sequence(root, SEQ)


def test_repeated_frame_is_named(exported, tmp_path):
    root = _copy(exported[0], tmp_path)
    path = _data(root, "cam-1.color.parquet")
    dup = pq.read_table(path).column("frame")[1].as_py()
    _rewrite(path, lambda tab: pa.concat_tables([tab, tab.slice(1, 1)]))
    with pytest.raises(ReleaseFormatError, match=rf"cam-1\.color\.parquet: column 'frame', frame {dup}: appears 2 times"):
        open_release_sequence(root, SEQ)


def test_annotation_gap_and_null_are_named(exported, tmp_path):
    root = _copy(exported[0], tmp_path)
    path = _data(root, "annotation.parquet")
    _rewrite(path, lambda tab: pa.concat_tables([tab.slice(0, 3), tab.slice(4)]))
    with pytest.raises(ReleaseFormatError, match=r"annotation\.parquet: column 'frame', frame 4: missing"):
        open_release_sequence(root, SEQ)
    root = _copy(exported[0], tmp_path / "b")
    path = _data(root, "annotation.parquet")

    def null_vertices(tab):
        rows = tab.to_pylist()
        rows[5]["vertices"] = None  # has_annotation stays true
        return pa.Table.from_pylist(rows, schema=tab.schema)

    _rewrite(path, null_vertices)
    with pytest.raises(ReleaseFormatError, match=r"annotation\.parquet: column 'vertices', frame 6: null value"):
        open_release_sequence(root, SEQ)


def test_failed_export_leaves_previous_release_intact(annotated, tmp_path, monkeypatch):
    import egopressure.io.release as release

    store = annotated.sequence(SEQ)
    r = refs(store)
    cfg = ExportConfig(release_dir=str(tmp_path / "rel"))
    rel = Path(run_export(store, r["ingest"], r["sync"], r["tracking"], None, r["shape"], cfg).summary["release_root"])
    before = {p.relative_to(tmp_path): p.read_bytes() for p in (tmp_path / "rel").rglob("*") if p.is_file()}

    def crash(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(release, "_publish", crash)
    with pytest.raises(OSError, match="disk full"):
        release.export_sequence(SequenceFrames(r["ingest"], r["sync"], r["tracking"]),
                                read_shape_annotation(r["shape"].path), rel, cfg)
    after = {p.relative_to(tmp_path): p.read_bytes() for p in (tmp_path / "rel").rglob("*") if p.is_file()}
    assert after == before  # no staging leftovers, nothing half-replaced
    monkeypatch.undo()
    # files removed behind the stage's back: the stage notices and exports again
    (rel / "data" / "p_001" / SEQ / "pressure.parquet").unlink()
    res = run_export(store, r["ingest"], r["sync"], r["tracking"], None, r["shape"], cfg)
    assert res.computed and (rel / "data" / "p_001" / SEQ / "pressure.parquet").is_file()
