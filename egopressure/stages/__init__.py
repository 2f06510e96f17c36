"""The pipeline's stages: the stage contract (`contract`: StageDef, stage keys,
references and results), the registry (`registry`: every stage with its run
function, config section and upstream stages, in pipeline order) and one
adapter module per stage (`ingest`, `sync`, `tracking`, `init`,
`calibration`, `pose`, `shape`, `qa`, `export`).

An adapter reads its inputs from the store, calls the algorithm (in `io/`,
`sync/`, `tracking/`, `init/`, `fit/`, `qa/`; they know nothing of the
store), writes its outputs under its stage file and returns a small result.
The orchestration layer (`tasks/`, `flows/`) generates its Prefect tasks and
the flow's wiring from the registry. Importing this package imports nothing.
"""
