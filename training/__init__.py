"""CPN model, shard dataset, trainer, TSDF grasp detector and closed-loop evaluation."""
