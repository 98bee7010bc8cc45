"""Metrics logging: TensorBoard by default, Weights & Biases when asked for and installed."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path


class _TensorBoard:
    def __init__(self, run: Path):
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(str(Path(run) / "logs"))

    def log(self, metrics: dict, step: int) -> None:
        for k, v in metrics.items():
            self.writer.add_scalar(k, v, step)

    def close(self) -> None:
        self.writer.close()


class _WandB:
    def __init__(self, run: Path, config):
        try:
            import wandb
        except ImportError:
            raise RuntimeError("logger 'wandb' needs the wandb package: pip install 'robodual[wandb]'") from None
        self.wandb = wandb
        self.run = wandb.init(project="robodual", dir=str(run), config=asdict(config))

    def log(self, metrics: dict, step: int) -> None:
        self.wandb.log(metrics, step=step)

    def close(self) -> None:
        self.run.finish()


def make_logger(kind: str, run: Path, config):
    if kind == "tensorboard":
        return _TensorBoard(run)
    if kind == "wandb":
        return _WandB(run, config)
    return None
