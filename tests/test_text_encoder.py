"""The frozen text encoder's cache is bounded and instructions have a length cap."""

import pytest

from robodual.common.text import MAX_INSTRUCTION_CHARS, TextEmbedder


@pytest.fixture(scope="module")
def embedder():
    return TextEmbedder(max_tokens=8, cache_size=4)


def test_the_cache_keeps_the_most_recent_instructions_only(embedder):
    embedder.clear_cache()
    lat, mask = embedder.encode([f"open drawer {i}" for i in range(10)])
    assert lat.shape[:2] == (10, 8) and mask.shape == (10, 8)
    assert list(embedder._cache) == [f"open drawer {i}" for i in range(6, 10)]
    embedder.encode(["open drawer 6"])  # a hit moves it to the back
    assert list(embedder._cache)[-1] == "open drawer 6"
    # entries own their memory: none keeps its whole batch alive
    for states, m in embedder._cache.values():
        assert states.untyped_storage().nbytes() == states.numel() * states.element_size()


def test_an_overlong_instruction_is_refused_before_tokenizing(embedder):
    with pytest.raises(ValueError, match=f"at most {MAX_INSTRUCTION_CHARS}"):
        embedder.encode(["x" * (MAX_INSTRUCTION_CHARS + 1)])
    with pytest.raises(ValueError, match="must be a string"):
        embedder.encode([None])
