"""WordNet for the offline labeller: Debian's ``wordnet-base`` files read with nltk's WordNetCorpusReader.

nltk only reads corpora under ``nltk.data.path`` and refuses symlinks that leave it, and the Debian files
lack ``lexnames`` (which nltk needs) and ``index.sense``: so the plain files are copied into
``<cache>/nltk_data/corpora/wordnet/``, ``lexnames`` is written there and ``index.sense`` left empty.
"""

from __future__ import annotations

import os
import pickle
import shutil
import tempfile
from functools import lru_cache
from pathlib import Path

from saaf.errors import SaafError
from saaf.io import cache_root, write_bytes

DEBIAN_WORDNET = Path("/usr/share/wordnet")

# WordNet 3.0's 45 lexicographer files, in their fixed numbering (nltk maps lexname ids through it).
LEXNAMES = (
    "adj.all adj.pert adv.all noun.Tops noun.act noun.animal noun.artifact noun.attribute noun.body "
    "noun.cognition noun.communication noun.event noun.feeling noun.food noun.group noun.location "
    "noun.motive noun.object noun.person noun.phenomenon noun.plant noun.possession noun.process "
    "noun.quantity noun.relation noun.shape noun.state noun.substance noun.time verb.body verb.change "
    "verb.cognition verb.communication verb.competition verb.consumption verb.contact verb.creation "
    "verb.emotion verb.motion verb.perception verb.possession verb.social verb.stative verb.weather adj.ppl"
).split()
_CAT = {"adj": 3, "adv": 4, "noun": 1, "verb": 2}
_NEEDED = ("data.noun", "index.noun", "data.adj", "index.adj", "noun.exc", "adj.exc")


def _complete(dest: Path) -> bool:
    return (dest / "lexnames").is_file() and all((dest / n).is_file() for n in _NEEDED)


def nltk_data_dir() -> Path:
    """``<cache>/nltk_data`` (``$SAAF_CACHE`` or ``~/.cache/saaf``)."""
    return cache_root() / "nltk_data"


def prepare_wordnet(source: str | Path = DEBIAN_WORDNET, target: str | Path | None = None) -> Path:
    """Copy Debian's WordNet files into an nltk data folder and add ``lexnames`` and ``index.sense``.

    Returns the nltk data folder (the one holding ``corpora/wordnet``). Idempotent.
    """
    source = Path(source)
    root = Path(target) if target is not None else nltk_data_dir()
    dest = root / "corpora" / "wordnet"
    if _complete(dest):
        return root
    missing = [n for n in _NEEDED if not (source / n).is_file()]
    if missing:
        raise SaafError(
            source,
            f"WordNet files missing ({', '.join(missing)}); install Debian's wordnet-base "
            "(apt-get install wordnet-base) for the offline labeller",
        )
    # Built under a temporary name and renamed into place, so that a process reading the corpus never
    # sees another process's half-copied files.
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".wordnet.", dir=dest.parent))
    os.chmod(tmp, 0o755)  # mkdtemp makes it private; the cache is a plain shared folder
    try:
        for p in source.iterdir():
            if p.is_file():
                shutil.copyfile(p, tmp / p.name)
        lines = [f"{i:02d}\t{name}\t{_CAT[name.split('.')[0]]}" for i, name in enumerate(LEXNAMES)]
        (tmp / "lexnames").write_text("\n".join(lines) + "\n")
        if not (tmp / "index.sense").exists():
            (tmp / "index.sense").write_text("")
        if _complete(dest):  # another process finished first
            return root
        if dest.exists():
            shutil.rmtree(dest, ignore_errors=True)  # an incomplete copy from an older saaf
        try:
            os.rename(tmp, dest)
        except OSError:
            if not _complete(dest):  # losing the race is fine when the winner's copy is complete
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return root


@lru_cache(maxsize=1)
def wordnet():
    """nltk's WordNetCorpusReader over the prepared Debian files (built once per process).

    nltk parses the index files (~147k lemmas) into its lemma map on every construction: 1.4 CPU s in
    each ``saaf fit`` process, about half the labels stage on a small scene. The parsed map is kept beside
    the corpus as a pickle (``lemma_map.pkl``, keyed by the index files' sizes and times and the nltk
    version) and read back with the reader built in 0.7 s; nltk offers no such cache, hence this subclass.
    """
    import nltk
    from nltk.corpus.reader.wordnet import WordNetCorpusReader

    root = prepare_wordnet()
    if str(root) not in nltk.data.path:
        nltk.data.path.insert(0, str(root))
    corpus = Path(str(nltk.data.find("corpora/wordnet")))

    class CachedWordNet(WordNetCorpusReader):
        def _load_lemma_pos_offset_map(self) -> None:
            cached = _read_lemma_map(corpus, nltk.__version__)
            if cached is not None:
                self._lemma_pos_offset_map.update(cached)
                return
            super()._load_lemma_pos_offset_map()
            _write_lemma_map(corpus, nltk.__version__, dict(self._lemma_pos_offset_map))

    return CachedWordNet(nltk.data.find("corpora/wordnet"), None)


def _index_key(corpus: Path, version: str) -> list:
    files = sorted(corpus.glob("index.*"))
    return [version] + [[p.name, p.stat().st_size, p.stat().st_mtime_ns] for p in files]


def _read_lemma_map(corpus: Path, version: str) -> dict | None:
    """The cached lemma map, or None when it is missing, stale or unreadable (then it is rebuilt)."""
    path = corpus / "lemma_map.pkl"
    try:
        with open(path, "rb") as f:
            key, lemma_map = pickle.load(f)
    except (OSError, pickle.UnpicklingError, EOFError, ValueError, TypeError):
        return None
    return lemma_map if key == _index_key(corpus, version) else None


def _write_lemma_map(corpus: Path, version: str, lemma_map: dict) -> None:
    """Write the cache atomically; a read-only corpus folder just goes without one."""
    try:
        write_bytes(corpus / "lemma_map.pkl", pickle.dumps((_index_key(corpus, version), lemma_map)))
    except OSError:
        pass
