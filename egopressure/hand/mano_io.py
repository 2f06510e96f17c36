"""Reading and writing MANO files without chumpy.

- ``load_mano(path)``: an official ``MANO_RIGHT.pkl`` / ``MANO_LEFT.pkl`` (a
  Python-2 pickle holding numpy arrays, a scipy.sparse ``J_regressor`` and
  chumpy objects) -> ``HandModel``, through ``RestrictedUnpickler``, which
  only rebuilds what such a file needs and refuses every other global, so a
  pickle cannot run code while it is read. The UV layout comes from
  ``MANO_UV_right.obj`` / ``MANO_UV_left.obj`` next to it (or ``uv_path``).
- ``save_mano_pickle(model, path)``: plain numpy arrays (and a scipy.sparse
  csc ``J_regressor``, as in the official file) under MANO's keys; this is
  what ``smplx.MANO(model_path=<dir>, is_rhand=..., use_pca=False,
  flat_hand_mean=True)`` loads (file names ``MANO_RIGHT.pkl`` / ``MANO_LEFT.pkl``).
- ``read_uv_obj`` / ``write_uv_obj``: the OBJ UV layout (``vt`` lines,
  ``f v/vt`` faces, 1-based; v origin at the bottom, the same convention as
  ``HandModel.uv_coords``).
"""

from __future__ import annotations

import _compat_pickle
import codecs
import os
import pickle
import re
from pathlib import Path

import numpy as np
import scipy.sparse

from egopressure.hand.model import HandModel

SMPLX_TIP_VERTEX_IDS = np.array([744, 320, 443, 554, 671])
"""MANO fingertip vertices (thumb, index, middle, ring, pinky) as smplx uses them."""
MANOPTH_TIP_VERTEX_IDS = np.array([745, 317, 444, 556, 673])
"""The same fingertips as manopth picks them."""

MANO_KEYS = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table", "f",
             "hands_components", "hands_mean")
"""Keys a MANO pickle must hold (``hands_coeffs``, ``J``, ``bs_style``, ``bs_type`` are optional)."""


# ----------------------------------------------------------------------------
# Stand-ins for the classes an official MANO pickle references


class ChumpyStandIn:
    """What a pickled ``chumpy`` object becomes: its state, with the wrapped array as ``.r`` / ``.x``.

    Only plain ``Ch`` objects (which wrap an array in ``x``) can be turned
    into arrays; a derived chumpy expression raises ValueError on ``.r``.
    """

    chumpy_class = "chumpy.ch.Ch"

    def __setstate__(self, state):
        if not isinstance(state, dict):
            raise pickle.UnpicklingError(f"unexpected state for a {self.chumpy_class} object: {type(state).__name__}")
        self.__dict__.update(state)

    @property
    def x(self) -> np.ndarray:
        if "x" not in self.__dict__:
            raise ValueError(f"{self.chumpy_class} object has no wrapped array 'x' (a derived chumpy expression)")
        return self.__dict__["x"]

    @property
    def r(self) -> np.ndarray:
        return np.asarray(self.x)


class SparseMatrixStandIn:
    """What a pickled scipy.sparse csc/csr matrix becomes; ``to_scipy()`` rebuilds it."""

    sparse_format = "csc"

    def __setstate__(self, state):
        if not isinstance(state, dict):
            raise pickle.UnpicklingError(f"unexpected state for a sparse matrix: {type(state).__name__}")
        self.__dict__.update(state)

    def to_scipy(self):
        d = self.__dict__
        shape = d.get("_shape", d.get("shape"))
        try:
            parts = (np.asarray(d["data"]), np.asarray(d["indices"]), np.asarray(d["indptr"]))
        except KeyError as exc:
            raise ValueError(f"pickled sparse matrix lacks {exc.args[0]!r}") from None
        cls = scipy.sparse.csc_matrix if self.sparse_format == "csc" else scipy.sparse.csr_matrix
        return cls(parts, shape=tuple(int(s) for s in shape))


def _stand_in(base: type, name: str, **attrs) -> type:
    return type(name, (base,), attrs)


_CSC = _stand_in(SparseMatrixStandIn, "CscStandIn", sparse_format="csc")
_CSR = _stand_in(SparseMatrixStandIn, "CsrStandIn", sparse_format="csr")
_STAND_INS = (ChumpyStandIn, SparseMatrixStandIn)


def _safe_reconstructor(cls, base, state):
    """copyreg._reconstructor restricted to stand-ins built on ``object`` (protocol 0/1 pickles)."""
    if base is not object or not (isinstance(cls, type) and issubclass(cls, _STAND_INS)):
        raise pickle.UnpicklingError(f"refusing to reconstruct {cls!r} from {base!r}")
    if state is not None:
        raise pickle.UnpicklingError("refusing a reconstructor with base state")
    return object.__new__(cls)


def _numpy_globals() -> dict[tuple[str, str], object]:
    try:
        from numpy._core import multiarray, numeric
    except ImportError:  # numpy < 2
        from numpy.core import multiarray, numeric  # type: ignore[no-redef]
    table = {("numpy", "ndarray"): np.ndarray, ("numpy", "dtype"): np.dtype}
    for mod in ("numpy.core.multiarray", "numpy._core.multiarray"):
        table[(mod, "_reconstruct")] = multiarray._reconstruct
        table[(mod, "scalar")] = multiarray.scalar
    for mod in ("numpy.core.numeric", "numpy._core.numeric"):
        table[(mod, "_frombuffer")] = numeric._frombuffer
    return table


_ALLOWED: dict[tuple[str, str], object] = {
    **_numpy_globals(),
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "object"): object,
    ("copyreg", "_reconstructor"): _safe_reconstructor,
    ("_codecs", "encode"): codecs.encode,  # bytes in protocol-2 pickles written by Python 3
}
for _mod in ("scipy.sparse", "scipy.sparse.csc", "scipy.sparse._csc", "scipy.sparse.csr", "scipy.sparse._csr"):
    _ALLOWED[(_mod, "csc_matrix")] = _CSC
    _ALLOWED[(_mod, "csr_matrix")] = _CSR


class RestrictedUnpickler(pickle.Unpickler):
    """An Unpickler for MANO files that resolves only an allowlist of globals.

    Allowed: numpy array/dtype/scalar reconstruction, scipy.sparse csc/csr
    matrices (rebuilt from their arrays by ``SparseMatrixStandIn``), any
    ``chumpy.*`` class (replaced by ``ChumpyStandIn``, never imported),
    ``set`` / ``frozenset`` and the copyreg reconstructor for those
    stand-ins. Everything else (``os.system``, ``builtins.eval``, ...) raises
    ``pickle.UnpicklingError`` naming the refused global.
    """

    def find_class(self, module: str, name: str):
        mod, nm = module, name
        # Python-2 names (e.g. __builtin__, copy_reg) as the default Unpickler maps them.
        if (mod, nm) in _compat_pickle.NAME_MAPPING:
            mod, nm = _compat_pickle.NAME_MAPPING[(mod, nm)]
        elif mod in _compat_pickle.IMPORT_MAPPING:
            mod = _compat_pickle.IMPORT_MAPPING[mod]
        if mod == "chumpy" or mod.startswith("chumpy."):
            return _stand_in(ChumpyStandIn, nm, chumpy_class=f"{mod}.{nm}")
        try:
            return _ALLOWED[(mod, nm)]
        except KeyError:
            raise pickle.UnpicklingError(
                f"refusing to load global {module}.{name}: MANO files only need numpy arrays, "
                "scipy.sparse matrices and chumpy arrays") from None


def restricted_load(file, encoding: str = "latin1"):
    """Unpickle ``file`` (a binary file object) with ``RestrictedUnpickler``; stand-ins stay as they are."""
    return RestrictedUnpickler(file, encoding=encoding).load()


def _plain(value):
    """Stand-ins -> numpy / scipy.sparse; other values unchanged."""
    if isinstance(value, ChumpyStandIn):
        return value.r
    if isinstance(value, SparseMatrixStandIn):
        return value.to_scipy()
    return value


def read_mano_pickle(path: str | os.PathLike) -> dict:
    """The dict of a MANO pickle with chumpy arrays and sparse matrices made plain (restricted load)."""
    path = Path(path)
    with open(path, "rb") as fh:
        try:
            data = restricted_load(fh)
        except pickle.UnpicklingError as exc:
            raise pickle.UnpicklingError(f"{path}: {exc}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a MANO pickle holds a dict, got {type(data).__name__}")
    return {str(k): _plain(v) for k, v in data.items()}


# ----------------------------------------------------------------------------
# UV OBJ


def read_uv_obj(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An OBJ's UV layout: ``uv`` (Nuv, 2), face vertex ids (F, 3) and face uv ids (F, 3), 0-based.

    Polygons are fan-triangulated; faces without ``/vt`` raise ValueError.
    """
    path = Path(path)
    uv, fv, fvt = [], [], []
    nv = 0
    with open(path, encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, start=1):
            parts = line.split()
            if not parts:
                continue
            if parts[0] == "v":
                nv += 1
            elif parts[0] == "vt":
                uv.append((float(parts[1]), float(parts[2])))
            elif parts[0] == "f":
                corners = []
                for tok in parts[1:]:
                    idx = tok.split("/")
                    if len(idx) < 2 or not idx[1]:
                        raise ValueError(f"{path}:{lineno}: face corner {tok!r} has no texture index")
                    vi, ti = int(idx[0]), int(idx[1])
                    corners.append((vi - 1 if vi > 0 else nv + vi, ti - 1 if ti > 0 else len(uv) + ti))
                for k in range(1, len(corners) - 1):
                    tri = (corners[0], corners[k], corners[k + 1])
                    fv.append([c[0] for c in tri])
                    fvt.append([c[1] for c in tri])
    if not fv:
        raise ValueError(f"{path}: no faces")
    return np.array(uv, dtype=np.float64).reshape(-1, 2), np.array(fv, dtype=np.int64), np.array(fvt, dtype=np.int64)


def align_uv_faces(faces: np.ndarray, obj_faces: np.ndarray, obj_uv_faces: np.ndarray, source: str = "UV OBJ") -> np.ndarray:
    """UV faces (F, 3) for ``faces``: each face's uv ids from the OBJ face with the same vertices.

    The OBJ may list faces in another order or start each face at another
    corner; raises ValueError (naming ``source``) if a face is missing.
    """
    lookup = {}
    for fv, ft in zip(np.asarray(obj_faces), np.asarray(obj_uv_faces)):
        lookup[tuple(sorted(fv.tolist()))] = dict(zip(fv.tolist(), ft.tolist()))
    out = np.empty_like(np.asarray(faces))
    for i, f in enumerate(np.asarray(faces)):
        corner = lookup.get(tuple(sorted(f.tolist())))
        if corner is None:
            raise ValueError(f"{source}: no face with vertices {f.tolist()} (face {i} of the model)")
        out[i] = [corner[v] for v in f.tolist()]
    return out


def write_uv_obj(model: HandModel, path: str | os.PathLike) -> Path:
    """Write the rest mesh with its UV layout as an OBJ (``v``, ``vt``, ``f v/vt``)."""
    if not model.has_uv:
        raise ValueError(f"model {model.name!r} has no UV layout to write")
    path = Path(path)
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(f"# {model.name}: {model.num_vertices} vertices, {model.num_faces} faces, metres\n")
        fh.writelines(f"v {x:.9g} {y:.9g} {z:.9g}\n" for x, y, z in model.v_template)
        fh.writelines(f"vt {u:.9g} {v:.9g}\n" for u, v in model.uv_coords)
        fh.writelines(f"f {a + 1}/{ta + 1} {b + 1}/{tb + 1} {c + 1}/{tc + 1}\n"
                      for (a, b, c), (ta, tb, tc) in zip(model.faces, model.uv_faces))
    return path


# ----------------------------------------------------------------------------
# load / save


def _side_from_name(path: Path) -> str | None:
    name = path.name.lower()
    if re.search(r"right", name):
        return "right"
    if re.search(r"left", name):
        return "left"
    return None


def _find_uv_obj(path: Path, side: str) -> Path | None:
    want = f"mano_uv_{side}.obj"
    if path.parent.is_dir():
        for cand in path.parent.iterdir():
            if cand.name.lower() == want:
                return cand
    return None


def load_mano(path: str | os.PathLike, uv_path: str | os.PathLike | None = None, side: str | None = None,
              tip_vertex_ids=SMPLX_TIP_VERTEX_IDS) -> HandModel:
    """Load an official MANO pickle (or one written by ``save_mano_pickle``) as a HandModel.

    ``side`` defaults to "right" / "left" from the file name. The UV layout is
    read from ``uv_path``, else from ``MANO_UV_<side>.obj`` beside the pickle;
    without one the model has empty UV arrays. ``tip_vertex_ids`` (thumb,
    index, middle, ring, pinky) default to smplx's choice. chumpy is never
    imported; any global outside the allowlist makes the load fail (see
    ``RestrictedUnpickler``). Errors name the file and the key.
    """
    path = Path(path)
    data = read_mano_pickle(path)
    side = side or _side_from_name(path)
    if side not in ("right", "left"):
        raise ValueError(f"{path}: cannot tell the hand side from the file name; pass side='right' or 'left'")
    missing = [k for k in MANO_KEYS if k not in data]
    if missing:
        raise ValueError(f"{path}: missing MANO key(s) {missing}")

    def arr(key, dtype=np.float64):
        value = data[key]
        if scipy.sparse.issparse(value):
            value = value.toarray()
        try:
            return np.asarray(value, dtype=dtype)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{path}: key {key!r} is not a numeric array ({exc})") from None

    kintree = arr("kintree_table", np.int64)
    if kintree.ndim != 2 or kintree.shape[0] != 2:
        raise ValueError(f"{path}: key 'kintree_table' must have shape (2, J), got {kintree.shape}")
    order = np.argsort(kintree[1])
    parents = kintree[0][order].copy()
    parents[(parents < 0) | (parents >= kintree.shape[1])] = -1
    faces = arr("f", np.int64)
    uv_coords = np.zeros((0, 2))
    uv_faces = np.zeros((0, 3), dtype=np.int64)
    uv_file = Path(uv_path) if uv_path is not None else _find_uv_obj(path, side)
    if uv_file is not None:
        uv_coords, obj_faces, obj_uv_faces = read_uv_obj(uv_file)
        uv_faces = align_uv_faces(faces, obj_faces, obj_uv_faces, source=str(uv_file))
    try:
        return HandModel(
            side=side,
            v_template=arr("v_template"),
            shapedirs=arr("shapedirs"),
            posedirs=arr("posedirs"),
            J_regressor=arr("J_regressor"),
            weights=arr("weights"),
            parents=parents,
            faces=faces,
            hands_components=arr("hands_components"),
            hands_mean=arr("hands_mean").reshape(-1),
            tip_vertex_ids=np.asarray(tip_vertex_ids, dtype=np.int64),
            uv_coords=uv_coords,
            uv_faces=uv_faces,
            name=str(path),
        )
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def mano_file_name(side: str) -> str:
    """smplx's file name for a side: MANO_RIGHT.pkl or MANO_LEFT.pkl."""
    return f"MANO_{side.upper()}.pkl"


def save_mano_pickle(model: HandModel, path: str | os.PathLike, hands_coeffs: np.ndarray | None = None) -> Path:
    """Write ``model`` as a MANO pickle of plain arrays; returns the file written.

    ``path`` is a file, or a directory that gets ``MANO_RIGHT.pkl`` /
    ``MANO_LEFT.pkl`` (smplx's names). Keys: v_template, shapedirs, posedirs,
    J_regressor (scipy.sparse csc, like the official file), weights,
    kintree_table (2, 16; root parent 2**32 - 1), f, hands_components,
    hands_mean, hands_coeffs ((N, 45), empty if not given), J (rest joints),
    bs_style "lbs", bs_type "lrotmin". The UV layout is not part of a MANO
    pickle: write it with ``write_uv_obj``.
    """
    path = Path(path)
    if path.is_dir():
        path = path / mano_file_name(model.side)
    data = {
        "v_template": np.array(model.v_template),
        "shapedirs": np.array(model.shapedirs),
        "posedirs": np.array(model.posedirs),
        "J_regressor": scipy.sparse.csc_matrix(np.array(model.J_regressor)),
        "weights": np.array(model.weights),
        "kintree_table": model.kintree_table,
        "f": np.array(model.faces, dtype=np.uint32),
        "hands_components": np.array(model.hands_components),
        "hands_mean": np.array(model.hands_mean),
        "hands_coeffs": np.zeros((0, 45)) if hands_coeffs is None else np.asarray(hands_coeffs, dtype=np.float64),
        "J": model.rest_joints(),
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        pickle.dump(data, fh, protocol=4)
    os.replace(tmp, path)
    return path

