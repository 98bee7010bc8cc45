import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import torch  # noqa: E402

torch.set_num_threads(1)


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def dual(tmp_path_factory):
    """A tiny trained dual system: dataset, generalist, its cache, a dual specialist."""
    from dual_fixtures import build_dual

    torch.manual_seed(0)
    return build_dual(tmp_path_factory.mktemp("dual"))


@pytest.fixture(autouse=True)
def _own_graph_cache(tmp_path_factory, monkeypatch):
    """Each test exports its specialist graphs into a cache of its own (never the user's
    ~/.cache, and never a file another test left)."""
    monkeypatch.setenv("ROBODUAL_GRAPH_CACHE", str(tmp_path_factory.mktemp("graphs")))
