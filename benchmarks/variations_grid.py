"""Picture grid of one Meta-World scene under each evaluation scene variation (docs/variations.png).

    python benchmarks/variations_grid.py [--task drawer-open] [--seed 100000] [--size 128] [--out docs/variations.png]

One column per variation (the clean scene first), one row per policy camera (topview, corner2),
all from the same episode seed: what `robodual eval --variations NAME` shows the policy on the
first step of that episode. Both cameras are policy cameras here, so `camera` perturbs both.
Prints the drawn parameters of each variation as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

CAMERAS = ["topview", "corner2"]


def render_grid(task: str, seed: int, size: int):
    """{column title: {camera: image}} and {variation: drawn parameters}."""
    from robodual.envs import make_env
    from robodual.envs.variations import VARIATIONS

    columns, params = {}, {}
    for name in [None, *VARIATIONS]:
        env = make_env("metaworld", task, seed=seed, cameras=CAMERAS, image_size=size,
                       **({"variations": [name]} if name else {}))
        try:
            obs = env.reset(seed=seed)
            columns[name or "clean"] = {c: obs["observation.images." + c] for c in CAMERAS}
            if name:
                params[name] = env.variation_params[name]
        finally:
            env.close()
    return columns, params


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="drawer-open")
    ap.add_argument("--seed", type=int, default=100_000)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--out", default=str(ROOT / "docs" / "variations.png"))
    a = ap.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns, params = render_grid(a.task, a.seed, a.size)
    n = len(columns)
    fig, axes = plt.subplots(len(CAMERAS), n, figsize=(1.45 * n, 1.45 * len(CAMERAS) + 0.35), dpi=100,
                             squeeze=False)
    for j, (title, imgs) in enumerate(columns.items()):
        for i, cam in enumerate(CAMERAS):
            ax = axes[i][j]
            ax.imshow(imgs[cam], interpolation="nearest")
            ax.set_xticks([]), ax.set_yticks([])
            if i == 0:
                ax.set_title(title, fontsize=8)
            if j == 0:
                ax.set_ylabel(cam, fontsize=8)
    fig.suptitle(f"Meta-World {a.task}, seed {a.seed}: robodual eval --variations NAME ({a.size} px policy views)",
                 fontsize=8)
    fig.tight_layout(pad=0.3, w_pad=0.2, h_pad=0.2)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    print(json.dumps({"out": str(out), "bytes": out.stat().st_size, "params": params}, indent=1))


if __name__ == "__main__":
    main()
