"""PyBullet rendering of the target satellite and reproducible dataset generation jobs."""
