"""The offline labeller's WordNet: the parsed lemma map cached beside the corpus equals nltk's own parse,
is what a later reader uses, and a stale or broken cache is rebuilt. Runs on a corpus prepared in a temp
folder: the real one under ``$SAAF_CACHE`` is read by every other process on the machine."""

from __future__ import annotations

import pickle

from saaf.labels import wordnet as W


def test_cached_lemma_map_equals_nltks_parse_and_a_stale_cache_is_rebuilt(tmp_path, monkeypatch):
    import nltk
    from nltk.corpus.reader.wordnet import WordNetCorpusReader

    monkeypatch.setenv("SAAF_CACHE", str(tmp_path))
    monkeypatch.setattr(nltk.data, "path", list(nltk.data.path))  # wordnet() puts the temp root first
    parses = []
    parse = WordNetCorpusReader._load_lemma_pos_offset_map

    def counted(self):
        parses.append(1)
        parse(self)

    W.wordnet.cache_clear()
    try:
        corpus = tmp_path / "nltk_data" / "corpora" / "wordnet"
        W.wordnet()  # prepares the corpus in tmp_path, parses the index files, writes lemma_map.pkl
        assert (corpus / "lemma_map.pkl").is_file()
        plain = WordNetCorpusReader(str(corpus), None)
        monkeypatch.setattr(WordNetCorpusReader, "_load_lemma_pos_offset_map", counted)

        # A later reader takes the map from the cache and parses nothing; it is nltk's parse.
        W.wordnet.cache_clear()
        cached = W.wordnet()
        assert parses == []
        assert dict(cached._lemma_pos_offset_map) == dict(plain._lemma_pos_offset_map)
        names = [s.name() for s in cached.synsets("mug", pos="n")]
        assert names and names == [s.name() for s in plain.synsets("mug", pos="n")]

        # A cache written under another key (other index files or nltk version) is not used, and is rewritten.
        (corpus / "lemma_map.pkl").write_bytes(pickle.dumps((["other"], {"mug": {"n": [1]}})))
        assert W._read_lemma_map(corpus, nltk.__version__) is None
        W.wordnet.cache_clear()
        again = W.wordnet()
        assert parses == [1]
        assert again._lemma_pos_offset_map["mug"] == plain._lemma_pos_offset_map["mug"]
        assert W._read_lemma_map(corpus, nltk.__version__) is not None
        (corpus / "lemma_map.pkl").write_bytes(b"truncated")
        assert W._read_lemma_map(corpus, nltk.__version__) is None
        W.wordnet.cache_clear()
        assert W.wordnet().synsets("apple", pos="n") and parses == [1, 1]
    finally:
        W.wordnet.cache_clear()  # later tests get a reader over the real corpus again
