"""The export-release and import-release flows: cached export tasks, and a
release slice imported into a fresh workspace that the training datasets read."""

import shutil

SEQ = "p_001_index_press_high_right"


def test_export_then_import_flows(prefect_server, sim_session_dir, tmp_path):
    from egopressure.io.store import Workspace
    from egopressure.learn.datasets import DatasetConfig, PressureDataset, annotated_sequences
    from egopressure.synth.gt_store import build_groundtruth_workspace
    from flows.export import export_release, import_release

    shared = sim_session_dir.parent / "gt-workspace"
    build_groundtruth_workspace(sim_session_dir, shared, sequences=[SEQ])
    ws = tmp_path / "ws"
    shutil.copytree(shared / "store", ws / "store")
    seq = Workspace(ws).sequence(SEQ)
    rows = export_release(str(ws))
    assert [(r["sequence"], r["computed"]) for r in rows] == [(seq.id, True)]
    assert rows[0]["summary"]["release_root"] == str(ws / "release" / seq.session)  # a release root per session
    again = export_release(str(ws))
    assert again[0]["computed"] is False and again[0]["key"] == rows[0]["key"]  # cached on the export stage key
    first = Workspace(ws).sequence(SEQ).info("export").write_id
    assert Workspace(ws).sequence(SEQ).info("export").write_id == first

    out = import_release(str(ws / "release" / seq.session), str(tmp_path / "imported"))
    # the root's name is the session it imports as: the round trip keeps the id
    assert out[0]["sequence"] == seq.id and all(v["computed"] for v in out[0]["stages"].values())
    assert Workspace(tmp_path / "imported").sequences() == [seq.id]
    seqs = annotated_sequences(tmp_path / "imported")
    ds = PressureDataset(seqs, "all", DatasetConfig(crop_size=32))
    orig = PressureDataset(annotated_sequences(ws, [SEQ]), "all", DatasetConfig(crop_size=32))
    assert len(ds) == len(orig) > 0
    a, b = ds[3], orig[3]
    assert (a["index"] == b["index"]).all()
    assert float((a["pressure"] - b["pressure"]).abs().max()) < 1e-4  # float32 poses -> same crops
