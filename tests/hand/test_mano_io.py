"""egopressure.hand.mano_io: official-format pickles without chumpy, refusal of code, UV OBJ, round trips."""

import os
import pickle
import sys
import types

import numpy as np
import pytest
import scipy.sparse

from egopressure.hand.mano_io import (
    SMPLX_TIP_VERTEX_IDS,
    ChumpyStandIn,
    RestrictedUnpickler,
    align_uv_faces,
    load_mano,
    read_mano_pickle,
    read_uv_obj,
    save_mano_pickle,
    write_uv_obj,
)
from egopressure.hand.synthetic import synthetic_hand


class _FakeChumpyModule:
    """Registers a stand-in ``chumpy.ch.Ch`` (the real chumpy is not installed) while pickling."""

    def __enter__(self):
        class Ch:
            """Pickles like chumpy.Ch: the wrapped array in ``x`` plus bookkeeping state."""

            def __init__(self, x):
                self.x = np.asarray(x, dtype=np.float64)
                self._dirty_vars = set()
                self._itr = None
                self._depends_on_deps = {}
                self._make_dense = False
                self._make_sparse = False

        Ch.__module__ = "chumpy.ch"
        Ch.__qualname__ = "Ch"
        self.saved = {k: sys.modules.get(k) for k in ("chumpy", "chumpy.ch")}
        pkg, mod = types.ModuleType("chumpy"), types.ModuleType("chumpy.ch")
        mod.Ch = Ch
        pkg.ch = mod
        sys.modules["chumpy"], sys.modules["chumpy.ch"] = pkg, mod
        return Ch

    def __exit__(self, *exc):
        for k, v in self.saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v


def _official_style_pickle(model, path):
    """Write ``model`` the way MANO_RIGHT.pkl is laid out: chumpy arrays, sparse J_regressor, protocol 2."""
    with _FakeChumpyModule() as Ch:
        data = {
            "hands_components": np.array(model.hands_components),
            "f": np.array(model.faces, dtype=np.uint32),
            "J_regressor": scipy.sparse.csc_matrix(np.array(model.J_regressor)),
            "kintree_table": model.kintree_table,
            "J": Ch(model.rest_joints()),
            "bs_style": "lbs",
            "hands_coeffs": np.zeros((4, 45)),
            "weights": Ch(model.weights),
            "posedirs": Ch(model.posedirs),
            "hands_mean": np.array(model.hands_mean),
            "v_template": Ch(model.v_template),
            "shapedirs": Ch(model.shapedirs),
            "bs_type": "lrotmin",
        }
        blob = pickle.dumps(data, protocol=2)
    # Python 2 / old numpy and scipy module paths, as in the official files.
    blob = blob.replace(b"cnumpy._core.multiarray\n", b"cnumpy.core.multiarray\n")
    blob = blob.replace(b"cscipy.sparse._csc\n", b"cscipy.sparse.csc\n")
    assert b"chumpy.ch" in blob and b"scipy.sparse.csc\n" in blob and b"numpy.core.multiarray\n" in blob
    path.write_bytes(blob)
    return path


def test_loads_an_official_format_pickle_without_chumpy(tmp_path):
    model = synthetic_hand("right")
    path = _official_style_pickle(model, tmp_path / "MANO_RIGHT.pkl")
    assert "chumpy" not in sys.modules
    loaded = load_mano(path)
    assert "chumpy" not in sys.modules
    assert loaded.side == "right" and not loaded.has_uv
    for name in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "parents", "faces",
                 "hands_components", "hands_mean"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(model, name), err_msg=name)
    np.testing.assert_array_equal(loaded.tip_vertex_ids, SMPLX_TIP_VERTEX_IDS)
    raw = read_mano_pickle(path)
    assert scipy.sparse.issparse(raw["J_regressor"]) and raw["J_regressor"].format == "csc"
    assert isinstance(raw["shapedirs"], np.ndarray) and raw["bs_type"] == "lrotmin"


def test_chumpy_stand_in_exposes_the_wrapped_array(tmp_path):
    with _FakeChumpyModule() as Ch:
        blob = pickle.dumps({"a": Ch(np.arange(6.0).reshape(2, 3))}, protocol=2)
    import io

    obj = RestrictedUnpickler(io.BytesIO(blob), encoding="latin1").load()["a"]
    assert isinstance(obj, ChumpyStandIn)
    np.testing.assert_array_equal(obj.r, np.arange(6.0).reshape(2, 3))
    np.testing.assert_array_equal(obj.x, obj.r)


class _Exploit:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


class _EvalExploit:
    def __reduce__(self):
        return eval, ("__import__('os').getcwd()",)


@pytest.mark.parametrize("payload", ["os.system", "eval"])
def test_refuses_a_pickle_that_would_run_code(tmp_path, payload):
    marker = tmp_path / "pwned"
    bad = _Exploit(str(marker)) if payload == "os.system" else _EvalExploit()
    path = tmp_path / "MANO_RIGHT.pkl"
    path.write_bytes(pickle.dumps({"v_template": np.zeros((3, 3)), "x": bad}, protocol=2))
    with pytest.raises(pickle.UnpicklingError, match="refusing to load global") as err:
        load_mano(path)
    assert str(path) in str(err.value)
    assert not marker.exists()


def test_missing_key_and_unknown_side_are_reported_with_the_file(tmp_path):
    model = synthetic_hand("right")
    path = save_mano_pickle(model, tmp_path / "hand_model.pkl")
    with pytest.raises(ValueError, match="side"):
        load_mano(path)
    assert load_mano(path, side="right").side == "right"
    data = read_mano_pickle(path)
    del data["posedirs"]
    broken = tmp_path / "MANO_LEFT.pkl"
    broken.write_bytes(pickle.dumps(data))
    with pytest.raises(ValueError, match="posedirs") as err:
        load_mano(broken)
    assert "MANO_LEFT.pkl" in str(err.value)


@pytest.mark.parametrize("side", ["right", "left"])
def test_save_then_load_round_trip_with_uv(tmp_path, side):
    model = synthetic_hand(side)
    path = save_mano_pickle(model, tmp_path)
    assert path.name == f"MANO_{side.upper()}.pkl"
    write_uv_obj(model, tmp_path / f"MANO_UV_{side}.obj")
    loaded = load_mano(path, tip_vertex_ids=model.tip_vertex_ids)
    assert loaded.side == side and loaded.has_uv
    for name in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "parents", "faces",
                 "hands_components", "hands_mean", "tip_vertex_ids", "uv_faces"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(model, name), err_msg=name)
    np.testing.assert_allclose(loaded.uv_coords, model.uv_coords, atol=1e-8)


def test_uv_faces_are_aligned_to_the_model_faces(tmp_path):
    model = synthetic_hand("right")
    path = write_uv_obj(model, tmp_path / "hand.obj")
    uv, fv, fvt = read_uv_obj(path)
    np.testing.assert_array_equal(fv, model.faces)
    # Shuffle the faces and rotate their corners: alignment recovers the model's order.
    rng = np.random.default_rng(0)
    perm = rng.permutation(len(fv))
    roll = rng.integers(0, 3, size=len(fv))
    fv2 = np.stack([np.roll(f, r) for f, r in zip(fv[perm], roll)])
    fvt2 = np.stack([np.roll(f, r) for f, r in zip(fvt[perm], roll)])
    np.testing.assert_array_equal(align_uv_faces(model.faces, fv2, fvt2), model.uv_faces)
    with pytest.raises(ValueError, match="no face"):
        align_uv_faces(model.faces, fv2[1:], fvt2[1:])
