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


def test_pooling_gives_the_encoders_sentence_embedding_token_states_or_both(embedder):
    import torch

    from robodual.common.text import TEXT_POOLINGS, pool_text_states

    states, mask = embedder.encode(["open the drawer", "pull out the drawer by its handle"])
    same = pool_text_states(states, mask, "tokens")
    assert same[0] is states and same[1] is mask
    sent, one = pool_text_states(states, mask, "mean")
    assert sent.shape == (2, 1, states.shape[-1]) and one.all() and one.shape == (2, 1)
    # the masked mean, L2-normalised (sentence-transformers' pooling for this model), at unit RMS
    for i in range(2):
        m = states[i][mask[i]].mean(0)
        assert torch.allclose(sent[i, 0], m / m.norm() * states.shape[-1] ** 0.5, atol=1e-5)
    assert torch.allclose(sent.pow(2).mean(-1), torch.ones(2, 1), atol=1e-5)
    # padding does not move the sentence embedding: the short instruction's mean ignores its pad tokens
    assert mask[0].sum() < mask[1].sum() and not torch.allclose(sent[0, 0], states[0].mean(0) / states[0].mean(0).norm()
                                                               * states.shape[-1] ** 0.5, atol=1e-3)
    both, bmask = pool_text_states(states, mask, "tokens+mean")
    assert both.shape == (2, states.shape[1] + 1, states.shape[-1])
    assert torch.equal(both[:, :1], sent) and torch.equal(both[:, 1:], states)
    assert bmask[:, 0].all() and torch.equal(bmask[:, 1:], mask)
    assert TEXT_POOLINGS == ("tokens", "mean", "tokens+mean")
    with pytest.raises(ValueError, match="text_pooling must be one of"):
        pool_text_states(states, mask, "max")


def test_paraphrases_are_nearer_their_own_task_than_the_opposite_one_as_sentence_embeddings():
    """Why "mean" pooling is worth training: on the three shared-scene pairs, every held-out
    paraphrase's sentence embedding is nearest a training phrasing of its own task, though
    "open" and "close" differ in one word. (Token states of different lengths cannot even be
    compared position by position.)"""
    import torch

    from robodual.common.text import pool_text_states, shared_text_embedder
    from robodual.envs.instructions import heldout_phrasings, training_phrasings

    e = shared_text_embedder()
    tasks = ["drawer-open", "drawer-close", "door-open", "door-close", "window-open", "window-close"]
    train = [(t, s) for t in tasks for s in training_phrasings("metaworld", t)]
    bank = pool_text_states(*e.encode([s for _, s in train]), "mean")[0][:, 0]
    for t in tasks:
        held = heldout_phrasings("metaworld", t)
        q = pool_text_states(*e.encode(held), "mean")[0][:, 0]
        nearest = (torch.nn.functional.normalize(q, dim=-1) @ torch.nn.functional.normalize(bank, dim=-1).T).argmax(1)
        assert [train[int(j)][0] for j in nearest] == [t] * len(held), (t, held)
