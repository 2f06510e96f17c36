"""The metric names and steps a stage task sends to MLflow (`tasks.mlflow_records.StageProgress`)."""

from egopressure.progress import RecordingProgress


def test_one_prefix_growing_steps_and_summaries_apart():
    from tasks.mlflow_records import StageProgress

    sink = RecordingProgress()
    p = StageProgress(sink, "pose")
    for batch in range(3):  # a per-batch counter that starts again at 0
        for it in range(4):
            p.metric("pose/loss_total", 10.0 - it, it)  # the library's own prefix
            p.metric("L_M", 1.0, it)  # unprefixed
    p.metric("pose/loss_total", 7.5)  # the stage's summary of the series
    p.metric("frames_annotated", 16.0)
    p.metric("loss_total", 7.5)  # the task again, from the stage's result
    p.metric("frames_annotated", 16.0)

    names = {n for n, _, _ in sink.metrics}
    assert names == {"pose/loss_total", "pose/L_M", "pose/final/loss_total", "pose/frames_annotated"}
    steps = [s for n, _, s in sink.metrics if n == "pose/loss_total"]
    assert steps == list(range(12))  # one curve, never back
    assert [s for n, _, s in sink.metrics if n == "pose/L_M"] == list(range(12))
    assert [(n, v) for n, v, s in sink.metrics if s is None] == [("pose/final/loss_total", 7.5),
                                                                  ("pose/frames_annotated", 16.0)]


def test_steps_that_already_grow_are_kept():
    from tasks.mlflow_records import StageProgress

    sink = RecordingProgress()
    p = StageProgress(sink, "shape")
    for s in (0, 1, 2, 5, 6):  # cumulative offsets from the library: unchanged
        p.metric("shape/loss_total", float(s), s)
    p.metric("shape/loss_total", 0.0, 3)  # back below the last one: continues after it
    assert [s for _, _, s in sink.metrics] == [0, 1, 2, 5, 6, 7]
    p.advance("shape frames", 1, 2)
    assert sink.advances == [("shape/shape frames", 1, 2)]  # the progress artifact strips "shape/"


def test_the_stage_task_logs_one_prefix_and_monotonic_steps_to_mlflow(tmp_path):
    """Through the real MlflowProgress and an sqlite run: the history of a
    series restarting per batch is one increasing curve under one prefix."""
    from mlflow.tracking import MlflowClient

    from tasks.mlflow_records import MlflowProgress, StageProgress, create_run

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    target = create_run(uri, "stages", "seq", artifact_location=(tmp_path / "art").as_uri())
    mlf = MlflowProgress(target)
    p = StageProgress(mlf, "calibration")
    for _ in range(2):
        for it in range(3):
            p.metric("calibration/loss_total", 1.0 / (it + 1), it)
    p.flush()
    c = MlflowClient(uri)
    assert set(c.get_run(target.run_id).data.metrics) == {"calibration/loss_total"}
    hist = sorted(m.step for m in c.get_metric_history(target.run_id, "calibration/loss_total"))
    assert hist == list(range(6))
