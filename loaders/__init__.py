"""RUBIK loaders: HF datasets, torch Datasets, curriculum sampling, verification. Installed as rubik_dataset.loaders."""
