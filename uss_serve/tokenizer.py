"""CLIP byte-level BPE tokenizer for the PE-Core text tower, and the noun-token reading of a text prompt.

The ids must be the ones the text tower was trained with, so `ClipTokenizer.encode` and `__call__` reproduce
open_clip's `SimpleTokenizer` (clean 'lower') id for id: ftfy + html-unescape twice + whitespace collapse +
lower-case, the CLIP pre-tokenisation regex, then BPE over a byte-to-unicode alphabet (REFERENCE.md section 2).
This module imports no torch: the server tokenizes text prompts itself and feeds the ids to the ONNX text graph.

Noun tokens. The paper keeps the pooled token plus the tokens of the nominal words; no POS tagger is available
here, so `ClipTokenizer.prompt` takes a deterministic reading: the content words of the description, i.e. every
letter word that is not a function word (article, determiner, pronoun, preposition, conjunction, auxiliary,
negation, filler), not an imperative tracking verb ("follow", "track", "go", "keep", ...) and not a verb that
only introduces an attribute ("wearing", "holding", ...); digits and number words ("two", "first") are kept, and
so are colour and clothing words, because they name the target. Punctuation and symbols are dropped. Every BPE
token of a kept word is kept, in order, whole words only, up to `max_nouns` tokens.
"""

from __future__ import annotations

import gzip
import hashlib
import html
import os
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from itertools import pairwise
from pathlib import Path

import ftfy
import numpy as np
import regex

DEFAULT_BPE_PATH = Path(__file__).parent / "data" / "bpe_simple_vocab_16e6.txt.gz"
NUM_MERGES = 48894  # CLIP keeps merges 1..48894 of the file (line 0 is a version header)
START_TOKEN, END_TOKEN = "<start_of_text>", "<end_of_text>"  # open_clip's spelling of the special tokens
START_ID, END_ID = 49406, 49407
VOCAB_SIZE = 49408  # 256 bytes + 256 '</w>' forms + merges + start/end
MAX_PROMPT_CHARS = 300  # longest accepted prompt text; bounds cleaning/BPE work per request (32 tokens is ~150)
_BPE_CACHE_SIZE = 20_000  # words; bounded because prompt text comes from clients

# CLIP's pre-tokeniser: the special tokens, English contractions, letter runs, single digits, other symbol runs.
_PRETOKEN = regex.compile(
    rf"{START_TOKEN}|{END_TOKEN}|'s|'t|'re|'ve|'m|'ll|'d|[\p{{L}}]+|[\p{{N}}]|[^\s\p{{L}}\p{{N}}]+",
    regex.IGNORECASE,
)

_FUNCTION_WORDS = frozenset(
    # articles and determiners
    "a an the this that these those some any each every all both either neither no another such other others "
    # pronouns (personal, possessive, reflexive, relative, interrogative, indefinite)
    "i me my mine myself you your yours yourself he him his himself she her hers herself it its itself we us our "
    "ours ourselves they them their theirs themselves who whom whose which what someone somebody anyone anybody "
    "everyone everybody "
    # prepositions
    "about above across after against along alongside among amid around at before behind below beneath beside "
    "besides between beyond by down during except for from in inside into like near next of off on onto out outside "
    "over past since through throughout till to toward towards under underneath until up upon via with within "
    "without "
    # conjunctions
    "and or but nor so yet if then than because while as although though whether when where whereas unless "
    # auxiliaries, modals and negation (also the stems left by contractions: "don't" -> "don", "'t")
    "be am is are was were been being do does did doing have has had having will would shall should can could may "
    "might must not don doesn didn isn aren wasn weren "
    # fillers and intensifiers
    "please just only very also there here now too really".split()
)
_TRACKING_VERBS = frozenset(
    "follow follows following track tracking trail go keep chase pursue find locate stay move come head walk look "
    "see watch let get start continue approach stick".split()
)
# Verbs that only introduce an attribute; the attribute words after them are what names the target.
_ATTRIBUTE_VERBS = frozenset("wear wears wearing dressed holding holds carrying carries".split())


def _byte_alphabet() -> dict[int, str]:
    """Map each byte 0..255 to a printable unicode character, so BPE never sees whitespace or control bytes.

    Printable Latin-1 bytes map to themselves; the other 68 bytes map, in order, to U+0100 onwards.
    """
    printable = [*range(ord("!"), ord("~") + 1), *range(ord("¡"), ord("¬") + 1), *range(ord("®"), ord("ÿ") + 1)]
    table = {b: chr(b) for b in printable}
    shifted = 0
    for b in range(256):
        if b not in table:
            table[b] = chr(256 + shifted)
            shifted += 1
    return table


def clean_text(text: str) -> str:
    """open_clip's 'lower' cleaning: fix mojibake, unescape HTML twice, collapse whitespace, lower-case."""
    text = html.unescape(html.unescape(ftfy.fix_text(text))).strip()
    return " ".join(text.split()).lower()


@lru_cache(maxsize=4)
def vocab_sha256(path: str | None = None) -> str:
    """SHA-256 of the BPE file, written into ONNX metadata so that server and exporter agree on the vocabulary."""
    return hashlib.sha256(Path(path or DEFAULT_BPE_PATH).read_bytes()).hexdigest()


@dataclass(frozen=True, eq=False)
class TextPrompt:
    """One tokenized text prompt, ready for the text graph (arrays are read-only)."""

    token_ids: np.ndarray  # int64 [context]: start, BPE ids, end, zero padding
    noun_index: np.ndarray  # int64 [max_nouns]: positions in token_ids of the kept tokens (>= 1), 0 = padding
    noun_mask: np.ndarray  # bool [max_nouns]: True where noun_index holds a real position
    words: list[str]  # the kept words, in order (a word may own several positions)
    text: str  # the cleaned text that was tokenized
    truncated: bool  # True when the text had more tokens than fit and was cut as CLIP does


class ClipTokenizer:
    """CLIP byte-level BPE, id-for-id equal to open_clip's SimpleTokenizer, plus text-prompt preparation."""

    def __init__(self, bpe_path: str | os.PathLike | None = None, context_length: int = 32):
        if not isinstance(context_length, int) or isinstance(context_length, bool) or context_length < 2:
            raise ValueError(f"context_length must be an int >= 2 (start and end tokens), got {context_length!r}")
        if bpe_path is not None and not isinstance(bpe_path, (str, os.PathLike)):
            raise ValueError(
                f"bpe_path must be a path or None, got {type(bpe_path).__name__} {bpe_path!r} "
                "(pass the context length as context_length=...)"
            )
        path = Path(bpe_path) if bpe_path is not None else DEFAULT_BPE_PATH
        if not path.is_file():
            raise FileNotFoundError(f"bpe_path: no BPE merges file at {str(path)!r}")
        lines = gzip.decompress(path.read_bytes()).decode("utf-8").split("\n")
        merges = [tuple(line.split()) for line in lines[1 : NUM_MERGES + 1]]
        if len(merges) != NUM_MERGES or any(len(m) != 2 for m in merges):
            raise ValueError(f"bpe_path: {str(path)!r} is not a CLIP merges file (expected {NUM_MERGES} pairs)")

        self._byte_to_char = _byte_alphabet()
        alphabet = list(self._byte_to_char.values())
        vocab = alphabet + [c + "</w>" for c in alphabet] + ["".join(m) for m in merges] + [START_TOKEN, END_TOKEN]
        self._ids = {piece: i for i, piece in enumerate(vocab)}
        if len(self._ids) != VOCAB_SIZE or self._ids[START_TOKEN] != START_ID or self._ids[END_TOKEN] != END_ID:
            raise ValueError(f"bpe_path: {str(path)!r} gives a vocabulary of {len(self._ids)}, expected {VOCAB_SIZE}")
        self._ranks = {pair: rank for rank, pair in enumerate(merges)}
        self._cache: dict[str, tuple[int, ...]] = {}
        self.context_length = context_length
        self.bpe_path = str(path)

    # --- BPE ---------------------------------------------------------------------------------------------
    def _bpe_ids(self, pretoken: str) -> tuple[int, ...]:
        """Ids of one pre-token: byte-map it, then merge the lowest-ranked adjacent pair until none is known."""
        cached = self._cache.get(pretoken)
        if cached is not None:
            return cached
        if pretoken in (START_TOKEN, END_TOKEN):  # CLIP keeps these whole (they are written in the text)
            return (self._ids[pretoken],)
        chars = "".join(self._byte_to_char[b] for b in pretoken.encode("utf-8"))
        word = [*chars[:-1], chars[-1] + "</w>"]  # '</w>' marks the end of a word
        while len(word) > 1:
            best = min(pairwise(word), key=lambda pair: self._ranks.get(pair, NUM_MERGES))
            if best not in self._ranks:
                break
            merged, i = [], 0
            while i < len(word):  # merge every occurrence, left to right, without overlap
                if i + 1 < len(word) and (word[i], word[i + 1]) == best:
                    merged.append(word[i] + word[i + 1])
                    i += 2
                else:
                    merged.append(word[i])
                    i += 1
            word = merged
        ids = tuple(self._ids[piece] for piece in word)
        if len(self._cache) >= _BPE_CACHE_SIZE:
            self._cache.clear()
        self._cache[pretoken] = ids
        return ids

    def _pieces(self, cleaned: str) -> list[tuple[str, tuple[int, ...]]]:
        """(pre-token, its ids) for already cleaned text."""
        return [(pretoken, self._bpe_ids(pretoken)) for pretoken in _PRETOKEN.findall(cleaned)]

    # --- public API --------------------------------------------------------------------------------------
    def encode(self, text: str) -> list[int]:
        """BPE ids of `text`, without start/end tokens."""
        _check_str(text)
        return [i for _, ids in self._pieces(clean_text(text)) for i in ids]

    def __call__(self, texts: str | Sequence[str]) -> np.ndarray:
        """int64 [n, context]: [start] + ids + [end], zero padded; too long is cut and ends with the end id."""
        if isinstance(texts, str):
            texts = [texts]
        if not isinstance(texts, Sequence):
            raise ValueError(f"texts must be a str or a sequence of str, got {type(texts).__name__}")
        out = np.zeros((len(texts), self.context_length), dtype=np.int64)
        for row, text in enumerate(texts):
            ids = self._frame([START_ID, *self.encode(text), END_ID])
            out[row, : len(ids)] = ids
        return out

    def prompt(self, text: str, max_nouns: int) -> TextPrompt:
        """Tokenize a user's target description and pick its noun tokens (module docstring)."""
        _check_str(text)
        if len(text) > MAX_PROMPT_CHARS:
            raise ValueError(f"text must be at most {MAX_PROMPT_CHARS} characters, got {len(text)}")
        if not isinstance(max_nouns, int) or isinstance(max_nouns, bool) or max_nouns < 0:
            raise ValueError(f"max_nouns must be an int >= 0, got {max_nouns!r}")
        cleaned = clean_text(text)
        if not cleaned:
            raise ValueError(f"text must contain something besides whitespace, got {text!r}")
        for special in (START_TOKEN, END_TOKEN):
            if special in cleaned:
                raise ValueError(f"text must not contain the reserved token {special!r}")

        pieces = self._pieces(cleaned)
        sequence = [START_ID] + [i for _, ids in pieces for i in ids] + [END_ID]
        truncated = len(sequence) > self.context_length
        last_content = self.context_length - 2  # highest position a content token keeps after truncation

        noun_index = np.zeros(max_nouns, dtype=np.int64)
        words: list[str] = []
        position, kept = 1, 0  # position 0 is the start token
        for pretoken, ids in pieces:
            fits = position + len(ids) - 1 <= last_content and kept + len(ids) <= max_nouns
            if _is_content_word(pretoken):
                if not fits:
                    break  # whole words only, in order: stop at the first that does not fit
                noun_index[kept : kept + len(ids)] = range(position, position + len(ids))
                kept += len(ids)
                words.append(pretoken)
            position += len(ids)

        token_ids = np.zeros(self.context_length, dtype=np.int64)
        framed = self._frame(sequence)
        token_ids[: len(framed)] = framed
        noun_mask = noun_index > 0
        for array in (token_ids, noun_index, noun_mask):
            array.setflags(write=False)
        return TextPrompt(token_ids, noun_index, noun_mask, words, cleaned, truncated)

    def _frame(self, sequence: list[int]) -> list[int]:
        """Cut a [start, ..., end] sequence to the context length, keeping the end id last (CLIP's rule)."""
        if len(sequence) <= self.context_length:
            return sequence
        return sequence[: self.context_length - 1] + [END_ID]


def _is_content_word(pretoken: str) -> bool:
    if pretoken.isnumeric():  # the pre-tokeniser splits numbers into single digits
        return True
    if not pretoken.isalpha():  # punctuation, symbols, emoji
        return False
    return pretoken not in _FUNCTION_WORDS and pretoken not in _TRACKING_VERBS and pretoken not in _ATTRIBUTE_VERBS


def _check_str(text: object) -> None:
    if not isinstance(text, str):
        raise ValueError(f"text must be a str, got {type(text).__name__}")
