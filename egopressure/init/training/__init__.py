"""Training of the init stage's built-in models (not run by the stage): the
PyTorch networks and their ONNX export (`nets`), training views from the rig
simulator (`synthdata`) and `build_models` (`build`), which writes the ONNX
files the stage loads. The stage's key covers these through the model files'
sha256, not their source."""
