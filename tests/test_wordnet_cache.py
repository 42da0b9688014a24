"""The offline labeller's WordNet: the parsed lemma map cached beside the corpus equals nltk's own parse."""

from __future__ import annotations

import pickle
from pathlib import Path

from saaf.labels import wordnet as W


def test_cached_lemma_map_equals_nltks_parse_and_a_stale_cache_is_rebuilt():
    import nltk
    from nltk.corpus.reader.wordnet import WordNetCorpusReader

    W.wordnet.cache_clear()
    cached = W.wordnet()  # builds or reads lemma_map.pkl
    corpus = Path(str(nltk.data.find("corpora/wordnet")))
    assert (corpus / "lemma_map.pkl").is_file()
    plain = WordNetCorpusReader(nltk.data.find("corpora/wordnet"), None)
    assert dict(cached._lemma_pos_offset_map) == dict(plain._lemma_pos_offset_map)
    names = [s.name() for s in cached.synsets("mug", pos="n")]
    assert names == [s.name() for s in plain.synsets("mug", pos="n")]

    # A cache written under another key (other index files or nltk version) is not used, and is rewritten.
    (corpus / "lemma_map.pkl").write_bytes(pickle.dumps((["other"], {"mug": {"n": [1]}})))
    assert W._read_lemma_map(corpus, nltk.__version__) is None
    W.wordnet.cache_clear()
    again = W.wordnet()
    assert again._lemma_pos_offset_map["mug"] == plain._lemma_pos_offset_map["mug"]
    assert W._read_lemma_map(corpus, nltk.__version__) is not None
    (corpus / "lemma_map.pkl").write_bytes(b"truncated")
    assert W._read_lemma_map(corpus, nltk.__version__) is None
    W.wordnet.cache_clear()
    assert W.wordnet().synsets("apple", pos="n")
