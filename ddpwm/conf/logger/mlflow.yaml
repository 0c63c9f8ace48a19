# MLflow with a SQLite backend store (the file store is deprecated in MLflow 3), one database per output root:
#   mlflow ui --backend-store-uri sqlite:///outputs/mlflow.db
# The project installs the tracking client (mlflow-skinny); the UI comes with the full package (pip install mlflow).
# The run id is kept in <stage folder>/mlflow_run_id, so ckpt_path=last continues the same MLflow run.
mlflow:
  _target_: lightning.pytorch.loggers.MLFlowLogger
  experiment_name: ${experiment_name}
  run_name: ${stage.name}
  tracking_uri: sqlite:///${paths.output_root}/mlflow.db
  artifact_location: ${paths.output_root}/mlartifacts
  tags: null
  log_model: false
  prefix: ""
