"""Small synthetic datasets for tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from robodual.data import LeRobotDatasetWriter

CAM = "observation.images.cam"


def write_synthetic_dataset(root: Path, episodes: int = 3, length: int = 12, size: int = 16, seed: int = 0,
                            cameras: tuple[str, ...] = (CAM,), state_dim: int = 4) -> Path:
    """Images whose brightness encodes the action, so a policy has something to learn; cameras
    after the first of `cameras` show it inverted (so the cameras differ)."""
    rng = np.random.default_rng(seed)
    features = {
        **{cam: {"dtype": "image", "shape": [size, size, 3], "names": ["height", "width", "channels"]}
           for cam in cameras},
        "observation.state": {"dtype": "float32", "shape": [state_dim],
                              "names": ["x", "y", "z", "grip", *(f"s{i}" for i in range(4, state_dim))][:state_dim]},
        "action": {"dtype": "float32", "shape": [4], "names": ["dx", "dy", "dz", "grip"]},
    }
    w = LeRobotDatasetWriter.create(root, fps=10, features=features, robot_type="test", use_videos=False)
    for e in range(episodes):
        act = rng.uniform(-1, 1, size=(length, 4)).astype(np.float32)
        img = np.broadcast_to(((act[:, :1] + 1) * 120).astype(np.uint8)[:, :, None, None], (length, size, size, 3)).copy()
        w.add_episode(
            {**{cam: img if i == 0 else 255 - img for i, cam in enumerate(cameras)}, "observation.state": rng.normal(size=(length, state_dim)).astype(np.float32), "action": act},
            task=["push the block", "open the drawer"][e % 2],
        )
    w.close()
    return root
