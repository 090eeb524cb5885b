"""RUBIK builder: nuScenes tree (or the embedded world) -> versioned release. Installed as rubik_dataset.builder."""
