# CSV + TensorBoard + MLflow at once.
defaults:
  - csv
  - tensorboard
  - mlflow
