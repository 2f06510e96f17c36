"""The MLflow model registry of the platform: trained pressure models and the
init stage's pose regressor as registered model versions, and `resolve_model`,
which turns a `models:/...` URI back into the one local file the loaders read.

Names (`REGISTERED_MODEL_NAMES`, the one place that maps models to names):
`egopressure-pvnet` (PressureVisionNet, with or without the keypoint channel),
`egopressure-pressureformer` (PressureFormer), `egopressure-regressor` (the
HaMeR-style pose regressor).

A pressure model version is the logged model of its training run
(`mlflow.pytorch.log_model`, "pt2" format: `torch.export`, loads back with
`mlflow.pytorch.load_model` as a graph module without this package), with
its signature (inferred on a batch of 2 training samples and the model's
output; PressureFormer is logged as (image, vertices) -> UV force-class logits)
and, as `extra_files/`, the step checkpoint and `experiment.json` of the
training: `resolve_model` returns that checkpoint, so `evaluate` reads the
same bytes as from the training folder (its cache key is the file's content)
and finds the experiment beside it. A regressor version is an ONNX model
(`model.onnx`, the file the init stage runs; a torch regressor's `.pt` beside
it in `extra_files/`).

Which file of a version `resolve_model` returns is the logged model's tag
`FILE_TAG` (a path inside the model's artifacts), also set on the version.
Downloads are cached under `model_cache_dir()` by registry, name and version
(a version's files never change), written to a temporary folder and published
by rename.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from egopressure.assets import register_uri_resolver
from egopressure.configbase import content_hash
from tasks.mlflow_records import MlflowTarget, create_run, end_run, mlflow_client, tracking_uri_scope

REGISTERED_MODEL_NAMES: dict[str, str] = {
    "pressure_vision_net": "egopressure-pvnet",
    "pressure_vision_net_keypoints": "egopressure-pvnet",
    "pressure_former": "egopressure-pressureformer",
    "pose_regressor": "egopressure-regressor",
}
"""Registered model name of each model kind (`ExperimentConfig.model.name`, and
"pose_regressor")."""

REGRESSOR_MODEL_NAME = REGISTERED_MODEL_NAMES["pose_regressor"]

FILE_TAG = "egopressure.file"
"""Tag of a logged model (and of its versions): the path, inside the model's
artifacts, of the file `resolve_model` returns."""

PIP_REQUIREMENTS = ["torch", "numpy"]
"""Requirements written with a model (inferring them takes seconds)."""

_URI = re.compile(r"^models:/(?P<name>[^/@]+)(?:/(?P<version>[^/]+)|@(?P<alias>[^/]+))?/?$")


@dataclass(frozen=True)
class RegisteredModel:
    """A logged (and maybe registered) model.

    Fields:
        model_uri: `models:/<name>/<version>` when registered, else the logged
            model's `models:/<model id>`.
        name: registered model name, or None.
        version: version number as a string, or None (not registered).
        model_id: MLflow's logged-model id.
    """

    model_uri: str
    name: str | None
    version: str | None
    model_id: str


def registered_name(model_name: str) -> str:
    """The registered model name of a model kind (`REGISTERED_MODEL_NAMES`)."""
    try:
        return REGISTERED_MODEL_NAMES[model_name]
    except KeyError:
        raise ValueError(f"model registry: no registered name for model {model_name!r} "
                         f"(known: {', '.join(sorted(REGISTERED_MODEL_NAMES))})") from None


def model_cache_dir() -> Path:
    """Where `resolve_model` keeps downloaded versions: `$EGOPRESSURE_MODEL_CACHE`,
    else `$XDG_CACHE_HOME/egopressure/models` (`~/.cache/egopressure/models`)."""
    if os.environ.get("EGOPRESSURE_MODEL_CACHE"):
        return Path(os.environ["EGOPRESSURE_MODEL_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "egopressure" / "models"


def is_model_uri(value: Any) -> bool:
    return isinstance(value, str) and value.startswith("models:/")


# -- logging and registering --------------------------------------------------------------------------


def _tag_values(tags: dict[str, Any] | None) -> dict[str, str]:
    return {str(k): (v if isinstance(v, str) else json.dumps(v, sort_keys=True, default=float))
            for k, v in (tags or {}).items()}


def _log_and_register(log_fn, target: MlflowTarget, name: str, file_in_model: str, tags: dict[str, Any] | None,
                      register: bool) -> RegisteredModel:
    """Run `log_fn(tags)` (an `mlflow.<flavor>.log_model` call into `target`'s
    run) with the fluent API on `target`'s server, then register the logged
    model as a version of `name` with `tags`."""
    import mlflow

    all_tags = {**_tag_values(tags), FILE_TAG: file_in_model}
    experiment_id = mlflow_client(target.tracking_uri).get_run(target.run_id).info.experiment_id
    with tracking_uri_scope(target.tracking_uri, experiment_id):  # the logged model in the run's experiment
        info = log_fn(all_tags)
        logged = RegisteredModel(info.model_uri, None, None, info.model_id)
        if not register:
            return logged
        try:
            mv = mlflow.register_model(info.model_uri, name, tags=all_tags)
        except Exception as e:
            raise RegistrationError(logged, f"{name}: {type(e).__name__}: {e}") from e
    return RegisteredModel(f"models:/{name}/{mv.version}", name, str(mv.version), info.model_id)


class RegistrationError(RuntimeError):
    """The model was logged (`logged`) but registering it as a version failed."""

    def __init__(self, logged: RegisteredModel, reason: str):
        super().__init__(f"{logged.model_uri} logged, not registered as {reason}")
        self.logged = logged


def pressure_former_uv(model):
    """PressureFormer as a module of tensors: (image (B, 3, H, W), vertices
    (B, 778, 3) metres, camera frame) -> U_pred (B, C, S, S) force-class
    logits on the UV map (what `torch.export` and a signature can carry)."""
    import torch

    class PressureFormerUVLogits(torch.nn.Module):
        def __init__(self, inner):
            super().__init__()
            self.inner = inner

        def forward(self, image, vertices):
            return self.inner(image, vertices).uv_logits

    return PressureFormerUVLogits(model).eval()


def log_pressure_model(target: MlflowTarget, cfg, checkpoint: str | os.PathLike, experiment_json: str | os.PathLike,
                       batch: dict, tags: dict[str, Any] | None = None, register: bool = True,
                       step: int = 0) -> RegisteredModel:
    """Log the model of a `fit` checkpoint into `target`'s run and register it
    under `registered_name(cfg.model.name)`.

    Args:
        target: the training run.
        cfg: the `ExperimentConfig` the checkpoint was trained with.
        checkpoint: the step checkpoint (`extra_files/<name>`, the file
            `resolve_model` returns).
        experiment_json: the training's `experiment.json` (beside it).
        batch: a collated batch of at least 2 training samples ("image"
            (B, C, H, W), "vertices" (B, 778, 3)); the first 2 are the input
            example and the signature's input (2: a batch of 1 would make
            `torch.export` fix the batch size).
        tags: version tags (str, or JSON-encoded).
        register: False: only log the model.
        step: the run's step the model belongs to (its metrics at that step,
            the test metrics, are linked to the logged model).
    """
    import mlflow.pytorch
    import torch
    from mlflow.models import infer_signature

    from egopressure.learn.experiment import load_experiment_checkpoint

    if batch["image"].shape[0] < 2:
        raise ValueError(f"log_pressure_model: the example batch has {batch['image'].shape[0]} sample(s), needs 2")
    model = load_experiment_checkpoint(checkpoint, cfg).cpu().eval()
    image = batch["image"][:2].float().cpu()
    if cfg.model.name == "pressure_former":
        module = pressure_former_uv(model)
        vertices = batch["vertices"][:2].float().cpu()
        with torch.no_grad():
            out = module(image[:, :3], vertices)
        inputs = {"image": image[:, :3].numpy(), "vertices": vertices.numpy()}
        example: Any = (inputs["image"], inputs["vertices"])
    else:
        module = model
        with torch.no_grad():
            out = module(image)
        inputs = image.numpy()
        example = inputs
    signature = infer_signature(inputs, out.numpy())
    ckpt = Path(checkpoint)

    def log(all_tags):
        return mlflow.pytorch.log_model(module, name=cfg.model.name, run_id=target.run_id, signature=signature,
                                        input_example=example, serialization_format="pt2",
                                        pip_requirements=PIP_REQUIREMENTS, tags=all_tags, step=step,
                                        extra_files=[str(ckpt), str(experiment_json)])

    return _log_and_register(log, target, registered_name(cfg.model.name), f"extra_files/{ckpt.name}", tags, register)


def _export_regressor_onnx(net, path: Path) -> Path:
    """The init stage's ONNX of an InitNet (as `egopressure.init.training.nets.export_onnx`
    writes `pose_regressor.onnx`)."""
    import torch

    from egopressure.init.training.nets import REGRESSOR_INPUT, REGRESSOR_OUTPUTS, PoseRegressor

    reg = PoseRegressor(net).eval()
    with torch.no_grad():
        torch.onnx.export(reg, (torch.zeros(1, 3, REGRESSOR_INPUT, REGRESSOR_INPUT),), str(path),
                          input_names=["image"], output_names=list(REGRESSOR_OUTPUTS), opset_version=17,
                          dynamo=False)
    return path


def _onnx_signature(path: Path):
    """Signature of an ONNX regressor: zeros of its input shape -> its outputs (onnxruntime)."""
    import numpy as np
    import onnxruntime as ort
    from mlflow.models import infer_signature

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    inp = sess.get_inputs()[0]
    x = np.zeros([d if isinstance(d, int) else 1 for d in inp.shape], np.float32)
    outs = sess.run(None, {inp.name: x})
    return infer_signature(x, {o.name: v for o, v in zip(sess.get_outputs(), outs)})


def register_regressor(path: str | os.PathLike, tracking_uri: str, tags: dict[str, Any] | None = None,
                       experiment: str = "egopressure-models", artifact_location: str | None = None
                       ) -> RegisteredModel:
    """Register a saved pose regressor as a version of `egopressure-regressor`
    (in one new run of `experiment`), as an MLflow ONNX model (`model.onnx`:
    servable with onnxruntime; `resolve_model` of the version returns it, what
    `assets.models.regressor` and `predictor_from` take).

    `path`: a HaMeR-format `.onnx` file, logged as it is; or a
    `save_regressor` torch file (`.pt`): its ONNX export (the init stage's
    HaMeR interface, as `egopressure.init.training.nets.export_onnx` writes
    `pose_regressor.onnx`) is the model and the torch file rides along as
    `extra_files/<name>.pt` (for fine-tuning)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"register_regressor: {p}: no such file")
    if p.suffix not in (".pt", ".onnx"):
        raise ValueError(f"register_regressor: {p}: expected a save_regressor .pt file or a HaMeR-format .onnx file")
    target = create_run(tracking_uri, experiment, f"register regressor {p.name}",
                        tags={"flow": "register-regressor", "source": str(p.resolve()),
                              "source_sha256": _sha256(p)}, artifact_location=artifact_location)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            onnx_path, extra = p, []
            if p.suffix == ".pt":
                from egopressure.learn.pose import load_regressor

                onnx_path, extra = _export_regressor_onnx(load_regressor(p), Path(tmp) / "pose_regressor.onnx"), [p]
            signature = _onnx_signature(onnx_path)

            def log(all_tags):
                import mlflow.onnx
                import onnx

                return mlflow.onnx.log_model(onnx.load(str(onnx_path)), name="pose_regressor", run_id=target.run_id,
                                             signature=signature, pip_requirements=["onnxruntime", "numpy"],
                                             tags=all_tags, save_as_external_data=False,
                                             extra_files=[str(f) for f in extra] or None)

            out = _log_and_register(log, target, REGRESSOR_MODEL_NAME, "model.onnx", tags, True)
    except BaseException:
        end_run(target, "FAILED")
        raise
    end_run(target, "FINISHED")
    return out


def _sha256(path: Path) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


# -- resolving ----------------------------------------------------------------------------------------


class ModelNotFoundError(LookupError):
    """A `models:/...` URI that names no registered model, version, alias or logged model."""


def _default_tracking_uri() -> str:
    import mlflow

    return mlflow.get_tracking_uri()


def _lookup(client, uri: str, registry: str) -> tuple[str, str, str | None]:
    """(cache folder, URI to download, FILE_TAG value or None) of a model URI."""
    from mlflow.exceptions import MlflowException

    m = _URI.match(uri)
    if m is None:
        raise ValueError(f"{uri!r}: not a model URI (models:/<name>/<version>, models:/<name>@<alias> or "
                         f"models:/<logged model id>)")
    name, version, alias = m["name"], m["version"], m["alias"]
    try:
        if version is None and alias is None:  # models:/m-<id>: a logged model, maybe never registered
            lm = client.get_logged_model(name)
            return f"logged/{lm.model_id}", f"models:/{lm.model_id}", lm.tags.get(FILE_TAG)
        mv = client.get_model_version_by_alias(name, alias) if alias else client.get_model_version(name, version)
    except MlflowException as e:
        what = f"alias {alias!r} of" if alias else (f"version {version} of" if version else "logged model")
        raise ModelNotFoundError(f"{uri}: no such model ({what} {name!r} not found in the registry at "
                                 f"{registry}: {e.message})") from None
    file_tag = mv.tags.get(FILE_TAG)
    model_id = mv.model_id or (mv.source[len("models:/"):] if str(mv.source).startswith("models:/m-") else None)
    if file_tag is None and model_id is not None:
        file_tag = client.get_logged_model(model_id).tags.get(FILE_TAG)
    return f"{mv.name}/{mv.version}", f"models:/{mv.name}/{mv.version}", file_tag


def resolve_model(uri_or_path: str | os.PathLike, tracking_uri: str | None = None,
                  cache_dir: str | os.PathLike | None = None) -> Path:
    """A local file for `uri_or_path`.

    A path (anything that is not a `models:/` string) comes back unchanged,
    as a `Path`. A model URI, `models:/<name>/<version>`,
    `models:/<name>@<alias>` or a logged model's `models:/<model id>`, is
    looked up in the registry of `tracking_uri` (default: MLflow's current
    tracking URI), its model's artifacts are downloaded once into
    `cache_dir` (default `model_cache_dir()`), keyed by registry, name and
    version (an alias is resolved to its version first), and the file its
    `FILE_TAG` names is returned: a pressure model's step checkpoint (with
    `experiment.json` beside it), a regressor's ONNX file.

    Raises:
        ModelNotFoundError: the URI names no model or version (the message
            names it and the registry).
        FileNotFoundError: the version's model has no such file.
    """
    if not is_model_uri(uri_or_path):
        return Path(uri_or_path)
    uri = str(uri_or_path)
    registry = tracking_uri or _default_tracking_uri()
    client = mlflow_client(registry)
    folder, source, file_tag = _lookup(client, uri, registry)
    cache = Path(cache_dir) if cache_dir is not None else model_cache_dir()
    final = cache / content_hash(registry)[:12] / folder
    if not (final / "MLmodel").is_file():
        _download(source, registry, final)
    rel = file_tag or _onnx_data(final)
    if rel is None:
        raise FileNotFoundError(f"{uri}: its model has no {FILE_TAG!r} tag and no ONNX flavor: which file to "
                                f"load is unknown (files in {final})")
    path = final / rel
    if not path.is_file():
        raise FileNotFoundError(f"{uri}: the model's {FILE_TAG} file {rel!r} is not among its artifacts ({final})")
    return path


def _download(source: str, registry: str, final: Path) -> None:
    import mlflow.artifacts

    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=final.parent))
    try:
        with tracking_uri_scope(registry):
            mlflow.artifacts.download_artifacts(artifact_uri=source, dst_path=str(tmp), tracking_uri=registry)
        if not (tmp / "MLmodel").is_file():
            raise FileNotFoundError(f"{source}: downloaded without an MLmodel file ({tmp})")
        try:
            os.replace(tmp, final)
        except OSError:  # another process published it first
            if not (final / "MLmodel").is_file():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def _onnx_data(folder: Path) -> str | None:
    """The model file of an ONNX-flavor MLflow model folder, or None."""
    import yaml

    flavors = yaml.safe_load((folder / "MLmodel").read_text()).get("flavors", {})
    return flavors.get("onnx", {}).get("data")


__all__ = ["FILE_TAG", "ModelNotFoundError", "REGISTERED_MODEL_NAMES", "REGRESSOR_MODEL_NAME", "RegisteredModel",
           "RegistrationError",
           "is_model_uri", "log_pressure_model", "model_cache_dir", "pressure_former_uv", "register_regressor",
           "registered_name", "resolve_model"]


def _resolve_from_environment(uri: str) -> Path:
    """`egopressure.assets.model_path`'s resolver: the registry of the process's
    MLflow tracking URI (`MLFLOW_TRACKING_URI`, set for the service's workers)."""
    return resolve_model(uri)


register_uri_resolver("models:/", _resolve_from_environment)
