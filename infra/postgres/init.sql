-- Run once by the postgres image on an empty data volume (infra/compose.yaml):
-- Prefect uses the "prefect" database (POSTGRES_DB), MLflow gets its own.
CREATE DATABASE mlflow;
