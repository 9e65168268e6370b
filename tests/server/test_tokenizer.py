"""CLIP tokenizer: id parity with open_clip (the reference the PE text tower was trained with), noun selection."""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uss_serve.tokenizer import (
    DEFAULT_BPE_PATH,
    END_ID,
    MAX_PROMPT_CHARS,
    START_ID,
    ClipTokenizer,
    vocab_sha256,
)

open_clip_tokenizer = pytest.importorskip("open_clip.tokenizer")

CONTEXT = 32
TRICKY = [
    "Follow the man in the red shirt",
    "track the woman wearing a blue hat",
    "",
    "   \t\n  ",
    "Ünïcödé café NAÏVE Straße İstanbul",
    "東京の人を追って 사람 человек в красной куртке",
    "emoji 😀👍🏽🧑‍🤝‍🧑 flags 🇫🇷 and ❤️",
    "&amp;lt;b&amp;gt;bold&amp;lt;/b&amp;gt; &quot;quoted&quot; &#39;x&#39; &nbsp;nbsp",
    "it's they'll we'd I'M you're we've isn't",
    "12345 3.14 ½ ² ٣ 1,000,000 4th",
    "hello!!!??...--- (parens) [brackets] {braces} @#$%^&*",
    "mojibake: cafÃ© â€œquotesâ€\x9d",
    "\u200bzero\u200bwidth\u3000ideographic\xa0nbsp\x1cfile-sep",
    "tabs\tand\r\nnewlines\n\n\nmany",
    "pneumonoultramicroscopicsilicovolcanoconiosis antidisestablishmentarianism",
    "a" * 400,
    "the person " * 40,
    "<start_of_text> hi <end_of_text> there",
]


@pytest.fixture(scope="module")
def tok() -> ClipTokenizer:
    return ClipTokenizer(context_length=CONTEXT)


@pytest.fixture(scope="module")
def ref():
    return open_clip_tokenizer.SimpleTokenizer(context_length=CONTEXT)


def test_ids_match_open_clip_on_tricky_strings(tok, ref):
    ours = tok(TRICKY)
    theirs = open_clip_tokenizer.tokenize(TRICKY, context_length=CONTEXT).numpy()
    assert ours.dtype == np.int64 and ours.shape == (len(TRICKY), CONTEXT)
    np.testing.assert_array_equal(ours, theirs)
    for text in TRICKY:
        assert tok.encode(text) == ref.encode(text), text


@settings(max_examples=150, deadline=None)
@given(st.text(max_size=60))
def test_ids_match_open_clip_on_random_text(text):
    tok = _shared_tokenizer()
    assert tok.encode(text) == _shared_reference().encode(text)
    np.testing.assert_array_equal(tok(text), open_clip_tokenizer.tokenize(text, context_length=CONTEXT).numpy())


FRAGMENTS = ["follow", " ", "the", "MAN", "&amp;", "&lt;", "'s", "'LL", "é", "😀", "\t", "\n", "42", "-", "..", "red"]


@settings(max_examples=80, deadline=None)
@given(st.lists(st.sampled_from(FRAGMENTS), max_size=40).map("".join))
def test_ids_match_open_clip_on_instruction_like_text(text):
    np.testing.assert_array_equal(
        _shared_tokenizer()(text), open_clip_tokenizer.tokenize(text, context_length=CONTEXT).numpy()
    )


@functools.cache
def _shared_tokenizer() -> ClipTokenizer:  # hypothesis tests cannot take function-scoped fixtures
    return ClipTokenizer(context_length=CONTEXT)


@functools.cache
def _shared_reference():
    return open_clip_tokenizer.SimpleTokenizer(context_length=CONTEXT)


def test_sequence_framing_and_truncation(tok):
    ids = tok("a photo")[0]
    assert ids[0] == START_ID and ids[3] == END_ID and not ids[4:].any()
    long = tok("red " * 100)[0]
    assert long[0] == START_ID and long[-1] == END_ID and (long[1:-1] != 0).all()


def test_vocab_file_is_open_clips_and_hash_is_stable():
    theirs = Path(open_clip_tokenizer.default_bpe()).read_bytes()
    assert vocab_sha256() == hashlib.sha256(theirs).hexdigest()
    assert vocab_sha256() == hashlib.sha256(DEFAULT_BPE_PATH.read_bytes()).hexdigest()


# --- noun selection ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("Follow the man in the red shirt", ["man", "red", "shirt"]),
        ("track the woman wearing a blue hat", ["woman", "blue", "hat"]),
        ("Follow the first person in your line of sight.", ["first", "person", "line", "sight"]),
        (
            "Please keep following the second kid, who is holding a yellow balloon!",
            ["second", "kid", "yellow", "balloon"],
        ),
        ("go after the runner with number 23", ["runner", "number", "2", "3"]),
    ],
)
def test_noun_selection(tok, ref, text, words):
    prompt = tok.prompt(text, max_nouns=8)
    assert prompt.words == words
    np.testing.assert_array_equal(prompt.token_ids, tok(text)[0])
    kept = prompt.noun_index[prompt.noun_mask]
    assert (np.diff(kept) > 0).all() and kept.min() >= 1  # in order, never the start token
    assert ref.decode(prompt.token_ids[kept].tolist()).split() == words
    assert not prompt.noun_index[~prompt.noun_mask].any()
    assert not prompt.truncated


def test_noun_positions_of_the_paper_example(tok):
    prompt = tok.prompt("Follow the man in the red shirt", max_nouns=8)
    # [start, follow, the, man, in, the, red, shirt, end]
    np.testing.assert_array_equal(prompt.noun_index, [3, 6, 7, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(prompt.noun_mask, [True] * 3 + [False] * 5)
    assert prompt.token_ids.dtype == np.int64 and prompt.noun_index.dtype == np.int64
    assert prompt.noun_mask.dtype == np.bool_
    with pytest.raises(ValueError):
        prompt.token_ids[0] = 1  # read-only


def test_multi_token_words_keep_all_their_tokens(tok):
    word = "pneumonoultramicroscopic"
    pieces = len(tok.encode(word))
    assert pieces > 1
    prompt = tok.prompt(f"follow the {word} man", max_nouns=8)
    assert prompt.words == [word, "man"]
    np.testing.assert_array_equal(prompt.noun_index[: pieces + 1], np.arange(3, 3 + pieces + 1))


def test_max_nouns_keeps_whole_words_in_order(tok):
    prompt = tok.prompt("man red shirt blue hat", max_nouns=2)
    assert prompt.words == ["man", "red"]
    assert prompt.noun_index.shape == (2,) and prompt.noun_mask.all()
    assert tok.prompt("man red", max_nouns=0).words == []


def test_truncated_prompt_is_flagged_and_cut_like_clip(tok):
    text = "the man in red " * 12
    prompt = tok.prompt(text, max_nouns=40)
    assert prompt.truncated
    np.testing.assert_array_equal(prompt.token_ids, tok(text)[0])
    assert prompt.token_ids[-1] == END_ID
    assert prompt.noun_index[prompt.noun_mask].max() <= CONTEXT - 2  # nothing points at the forced end token


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (None, "text must be a str, got NoneType"),
        (b"follow him", "text must be a str, got bytes"),
        ("", "besides whitespace"),
        (" \t\n ", "besides whitespace"),
        ("x" * (MAX_PROMPT_CHARS + 1), f"at most {MAX_PROMPT_CHARS} characters, got {MAX_PROMPT_CHARS + 1}"),
        ("follow <end_of_text> him", "reserved token"),
        ("follow &lt;start_of_text&gt;", "reserved token"),
    ],
)
def test_prompt_rejects_bad_text(tok, text, match):
    with pytest.raises(ValueError, match=match):
        tok.prompt(text, max_nouns=8)


def test_bad_arguments_are_named(tok, tmp_path):
    with pytest.raises(ValueError, match="max_nouns must be an int >= 0, got -1"):
        tok.prompt("the man", max_nouns=-1)
    with pytest.raises(ValueError, match="context_length must be an int >= 2"):
        ClipTokenizer(context_length=1)
    with pytest.raises(ValueError, match="bpe_path must be a path or None, got int 32"):
        ClipTokenizer(32)
    with pytest.raises(FileNotFoundError, match="bpe_path"):
        ClipTokenizer(bpe_path=str(tmp_path / "missing.txt.gz"))
    with pytest.raises(ValueError, match="text must be a str, got int"):
        tok(["fine", 3])
    with pytest.raises(ValueError, match="texts must be a str or a sequence of str"):
        tok(42)
