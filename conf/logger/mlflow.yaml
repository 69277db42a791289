# MLflow beside TensorBoard (pip install 'rl-cli[mlflow]'). A sweep's jobs share one experiment: the sweep dir's name.
mlflow:
  tracking_uri: null  # e.g. file:/abs/path/mlruns or http://host:5000; null: MLflow's own (MLFLOW_TRACKING_URI)
  experiment: null    # null: the sweep directory's name for a sweep's jobs, else rl_cli
  run_name: null      # null: the run directory's name
