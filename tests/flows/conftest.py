"""Flow tests run against the real Prefect server (and, where several
processes log, the real MLflow server) of `tests/conftest.py`: ephemeral mode
does not mix with process workers."""
