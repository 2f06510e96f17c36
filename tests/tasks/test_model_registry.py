"""The pose regressor in the model registry and `resolve_model` (`tasks.model_registry`),
on an sqlite tracking URI in the test's folder."""

from pathlib import Path

import numpy as np
import pytest

BUILTIN_REGRESSOR = Path(__file__).resolve().parents[2] / "egopressure" / "models" / "pose_regressor.onnx"


@pytest.fixture
def registry(tmp_path, monkeypatch):
    monkeypatch.setenv("EGOPRESSURE_MODEL_CACHE", str(tmp_path / "cache"))
    return f"sqlite:///{tmp_path / 'mlflow.db'}", (tmp_path / "artifacts").as_uri()


def test_a_torch_regressor_is_registered_with_its_onnx_export(registry, tmp_path):
    """A `save_regressor` file -> a version of egopressure-regressor whose
    resolved file is its ONNX export, which runs like the torch regressor."""
    import onnxruntime as ort
    import torch

    from egopressure.init.training.nets import REGRESSOR_INPUT, InitNet, PoseRegressor
    from egopressure.learn.pose import load_regressor, save_regressor
    from tasks.model_registry import REGRESSOR_MODEL_NAME, resolve_model, register_regressor

    uri, art = registry
    torch.manual_seed(0)
    net = InitNet(0.25)
    net._width = 0.25  # what save_regressor records (as the regressor builds do)
    pt = save_regressor(tmp_path / "regressor.pt", net, {"note": "test"})
    reg = register_regressor(pt, uri, tags={"pretrain_views": 0}, artifact_location=art)
    assert (reg.name, reg.version) == (REGRESSOR_MODEL_NAME, "1")
    assert reg.model_uri == "models:/egopressure-regressor/1"

    onnx_path = resolve_model(reg.model_uri, uri)
    assert onnx_path.name == "model.onnx" and (onnx_path.parent / "extra_files" / "regressor.pt").is_file()
    x = np.random.default_rng(0).random((1, 3, REGRESSOR_INPUT, REGRESSOR_INPUT), dtype=np.float32)
    got = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"]).run(None, {"image": x})
    with torch.no_grad():
        want = PoseRegressor(load_regressor(pt)).eval()(torch.from_numpy(x))
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w.numpy(), rtol=1e-4, atol=1e-4)

    from mlflow.tracking import MlflowClient

    c = MlflowClient(uri)
    mv = c.get_model_version(REGRESSOR_MODEL_NAME, "1")
    assert mv.tags["pretrain_views"] == "0"
    logged = c.get_logged_model(reg.model_id)  # filed with its run, under the experiment's artifact root
    assert logged.experiment_id == c.get_run(mv.run_id).info.experiment_id
    assert logged.artifact_location.startswith(art)


def test_an_onnx_regressor_is_registered_and_resolves_to_the_same_bytes(registry):
    from tasks.model_registry import ModelNotFoundError, register_regressor, resolve_model

    uri, art = registry
    reg = register_regressor(BUILTIN_REGRESSOR, uri, artifact_location=art)
    path = resolve_model(reg.model_uri, uri)
    assert path.suffix == ".onnx" and path.read_bytes() == BUILTIN_REGRESSOR.read_bytes()
    assert resolve_model(reg.model_uri, uri) == path  # cached by registry, name and version

    with pytest.raises(ModelNotFoundError, match=r"models:/egopressure-regressor/5: .*version 5"):
        resolve_model("models:/egopressure-regressor/5", uri)
    with pytest.raises(ModelNotFoundError, match=r"models:/no-such-model/1"):
        resolve_model("models:/no-such-model/1", uri)
    with pytest.raises(ModelNotFoundError, match=r"alias 'champion'"):
        resolve_model("models:/egopressure-regressor@champion", uri)
    from mlflow.tracking import MlflowClient

    MlflowClient(uri).set_registered_model_alias("egopressure-regressor", "champion", "1")
    assert resolve_model("models:/egopressure-regressor@champion", uri) == path
    with pytest.raises(FileNotFoundError, match="register_regressor: .*nope.onnx"):
        register_regressor(BUILTIN_REGRESSOR.with_name("nope.onnx"), uri)


def test_the_init_stage_and_the_benchmarks_take_a_registered_regressor(registry, monkeypatch):
    """`assets.models.regressor: models:/egopressure-regressor/1` is the
    registered ONNX for the init stage (its files, hence its stage key) and for
    `predictor_from`, resolved through the process's MLflow tracking URI."""
    from egopressure.assets import model_path
    from egopressure.init.config import InitConfig, resolved_models
    from egopressure.learn.pose import OnnxPosePredictor, predictor_from
    from tasks.model_registry import register_regressor, resolve_model

    uri, art = registry
    reg = register_regressor(BUILTIN_REGRESSOR, uri, artifact_location=art)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    path = resolve_model(reg.model_uri, uri)
    cfg = InitConfig.model_validate({"assets": {"models": {"regressor": reg.model_uri}}})
    assert resolved_models(cfg)["regressor"] == path
    assert isinstance(predictor_from(reg.model_uri), OnnxPosePredictor)
    assert model_path("relative/file.onnx") == Path("relative/file.onnx")  # paths pass through
    with pytest.raises(ValueError, match=r"s3://bucket/x.onnx.*no resolver.*models:/"):
        model_path("s3://bucket/x.onnx")
