"""uss_serve.core.MemoryBank against a numpy reference, the graph contract, zero-copy views and threads."""

from __future__ import annotations

import gc
import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uss_serve import core
from uss_serve.model_config import example_step_inputs, get_config


class ReferenceBank:
    """The documented semantics in plain numpy: a deque of the last `length` frames plus an anchor.

    A frame pushed k pushes ago (k = 1 for the latest) has age k; storage slot i holds push number n
    with (n - 1) % length == i.
    """

    def __init__(self, views, length, tokens, channels, dtype):
        self.shape = (views, length + 1, tokens, channels)
        self.length, self.dtype = length, np.dtype(dtype)
        self.frames: list[np.ndarray] = []  # every push since reset, oldest first
        self.anchor: np.ndarray | None = None  # [v, p, c]
        self.anchor_at = 0

    def push(self, frame):
        self.frames.append(frame.astype(self.dtype))

    def set_anchor(self, anchor):
        full = np.broadcast_to(anchor, self.shape[:1] + self.shape[2:]) if anchor.ndim == 2 else anchor
        self.anchor, self.anchor_at = full.astype(self.dtype), len(self.frames)

    def storage_ages_valid(self):
        s = self.length + 1
        ages, valid = np.zeros(s, np.float32), np.zeros(s, bool)
        for k in range(1, min(len(self.frames), self.length) + 1):  # the k-th latest push, still in the ring
            ages[(len(self.frames) - k) % self.length] = k
            valid[(len(self.frames) - k) % self.length] = True
        if self.anchor is not None:
            ages[-1], valid[-1] = len(self.frames) - self.anchor_at + 1, True
        return ages, valid

    def check(self, bank):
        ages, valid = self.storage_ages_valid()
        np.testing.assert_array_equal(bank.ages(), ages)
        np.testing.assert_array_equal(bank.valid(), valid)
        storage = bank.storage()
        for slot in np.flatnonzero(valid[:-1]):
            n = len(self.frames) - int(ages[slot])  # index into frames
            np.testing.assert_array_equal(storage[:, slot], self.frames[n])
        if self.anchor is not None:
            np.testing.assert_array_equal(storage[:, -1], self.anchor)
        assert bank.frames_pushed == len(self.frames)
        assert bank.filled == int(valid[:-1].sum())
        assert bank.has_anchor == (self.anchor is not None)


ops = st.lists(
    st.sampled_from(["push", "push", "push", "anchor_shared", "anchor_views", "clear", "reset"]), max_size=25
)


@settings(max_examples=40, deadline=None)
@given(
    views=st.integers(1, 3),
    length=st.integers(0, 5),
    tokens=st.integers(1, 4),
    channels=st.integers(1, 3),
    dtype=st.sampled_from(["float32", "float16"]),
    program=ops,
    seed=st.integers(0, 2**16),
)
def test_property_matches_numpy_reference(views, length, tokens, channels, dtype, program, seed):
    rng = np.random.default_rng(seed)
    bank = core.MemoryBank(views, length, tokens, channels, dtype)
    ref = ReferenceBank(views, length, tokens, channels, dtype)
    for op in program:
        if op == "push":
            frame = rng.standard_normal((views, tokens, channels)).astype(np.float32)
            bank.push(frame)
            ref.push(frame)
        elif op == "anchor_shared":
            anchor = rng.standard_normal((tokens, channels)).astype(np.float32)
            bank.set_anchor(anchor)
            ref.set_anchor(anchor)
        elif op == "anchor_views":
            anchor = rng.standard_normal((views, tokens, channels)).astype(np.float16)
            bank.set_anchor(anchor)
            ref.set_anchor(anchor)
        elif op == "clear":
            bank.clear_anchor()
            ref.anchor = None
        else:
            bank.reset()
            ref = ReferenceBank(views, length, tokens, channels, dtype)
            assert not bank.storage().any()  # reset zeroes the storage
        ref.check(bank)


def test_ages_follow_the_documented_step_convention():
    bank = core.MemoryBank(1, 3, 2, 2)
    frame = np.ones((1, 2, 2), np.float32)
    np.testing.assert_array_equal(bank.valid(), [False] * 4)
    bank.push(frame)  # step 0 pushes its frame tokens ...
    bank.set_anchor(frame[0])  # ... and the mask prompt's anchor for the same frame
    np.testing.assert_array_equal(bank.ages(), [1, 0, 0, 1])  # at step 1: both are one frame old
    for _ in range(3):
        bank.push(frame)
    np.testing.assert_array_equal(bank.ages(), [1, 3, 2, 4])  # slot 0 was overwritten by push 4
    np.testing.assert_array_equal(bank.valid(), [True] * 4)
    bank.clear_anchor()
    np.testing.assert_array_equal(bank.ages(), [1, 3, 2, 0])
    np.testing.assert_array_equal(bank.valid(), [True, True, True, False])


def test_length_zero_has_only_the_anchor():
    bank = core.MemoryBank(2, 0, 3, 4)
    assert bank.shape == (2, 1, 3, 4) and bank.slots == 1 and bank.length == 0
    bank.push(np.ones((2, 3, 4), np.float32))
    assert bank.frames_pushed == 1 and bank.filled == 0 and not bank.valid().any()
    bank.set_anchor(np.full((2, 3, 4), 7, np.float32))
    np.testing.assert_array_equal(bank.storage(), np.full((2, 1, 3, 4), 7, np.float32))
    np.testing.assert_array_equal(bank.ages(), [1.0])


def test_matches_the_step_graph_contract():
    cfg = get_config("tiny")
    feeds = example_step_inputs(cfg)
    bank = core.MemoryBank(cfg.views, cfg.memory_length, cfg.num_tokens, cfg.dim)
    assert bank.storage(batched=True).shape == feeds["memory"].shape  # [b=1, v, s, p, c]
    assert bank.storage(batched=True).dtype == feeds["memory"].dtype
    assert bank.ages(batched=True).shape == feeds["memory_age"].shape
    assert bank.ages().dtype == feeds["memory_age"].dtype
    assert bank.valid(batched=True).shape == feeds["memory_valid"].shape
    assert bank.valid().dtype == feeds["memory_valid"].dtype
    assert bank.storage().flags.c_contiguous  # ONNX Runtime takes it without a copy


def test_storage_is_a_live_read_only_zero_copy_view():
    bank = core.MemoryBank(2, 2, 3, 4)
    view, batched = bank.storage(), bank.storage(batched=True)
    assert np.shares_memory(view, bank.storage()) and np.shares_memory(view, batched)
    assert np.shares_memory(view[None], view)  # the documented alternative to batched=True
    frame = np.arange(24, dtype=np.float32).reshape(2, 3, 4)
    bank.push(frame)
    np.testing.assert_array_equal(view[:, 0], frame)  # the earlier view sees the push: no copy anywhere
    np.testing.assert_array_equal(batched[0, :, 0], frame)
    with pytest.raises(ValueError, match="read-only"):
        view[0, 0, 0, 0] = 1.0
    del bank
    gc.collect()
    assert view.sum() == frame.sum()  # the view keeps the bank alive


def test_float16_storage_and_strided_input():
    bank = core.MemoryBank(1, 2, 3, 4, dtype=np.float16)
    assert bank.dtype == "float16" and bank.storage().dtype == np.float16
    frame = np.random.default_rng(0).standard_normal((1, 4, 3)).astype(np.float32).transpose(0, 2, 1)
    assert not frame.flags.c_contiguous
    bank.push(frame)
    np.testing.assert_array_equal(bank.storage()[:, 0], frame.astype(np.float16))
    assert "float16" in repr(bank) and "frames_pushed=1" in repr(bank)


def test_threads_push_and_read_concurrently():
    """Each thread drives its own bank, and all of them also push into one shared bank."""
    views, length, tokens, channels, pushes, workers = 2, 4, 64, 32, 50, 6
    shared = core.MemoryBank(views, length, tokens, channels)
    errors: list[BaseException] = []

    def work(worker: int):
        try:
            own = core.MemoryBank(views, length, tokens, channels)
            ref = ReferenceBank(views, length, tokens, channels, "float32")
            rng = np.random.default_rng(worker)
            for i in range(pushes):
                frame = rng.standard_normal((views, tokens, channels)).astype(np.float32)
                own.push(frame)
                ref.push(frame)
                shared.push(np.full((views, tokens, channels), worker * 1000 + i, np.float32))
                shared.ages(), shared.valid(), shared.storage()
                if i % 10 == 0:
                    ref.check(own)
            ref.check(own)
        except BaseException as exc:  # surfaced in the main thread below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(w,)) for w in range(workers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    assert shared.frames_pushed == workers * pushes
    np.testing.assert_array_equal(np.sort(shared.ages()[:-1]), np.arange(1, length + 1))
    storage = shared.storage()
    for slot in range(length):  # every slot holds one whole frame: no torn writes
        assert np.unique(storage[:, slot]).size == 1


@pytest.mark.parametrize(
    ("args", "kwargs", "error", "pattern"),
    [
        ((0, 2, 4, 8), {}, ValueError, r"^views: got 0, expected an integer in \[1, "),
        ((1, -1, 4, 8), {}, ValueError, r"^length: got -1, expected an integer >= 0"),
        ((1, 2, 0, 8), {}, ValueError, r"^tokens: got 0"),
        ((1, 2, 4, -3), {}, ValueError, r"^channels: got -3, expected an integer >= 1"),
        ((1, 2, 4, 8), {"dtype": "int8"}, ValueError, r"^dtype: got 'int8', expected one of float32, float16"),
        ((1000, 1000, 1 << 20, 1 << 20), {}, ValueError, r"^views \* \(length \+ 1\) \* tokens \* channels: got"),
    ],
)
def test_bad_constructor_arguments(args, kwargs, error, pattern):
    with pytest.raises(error, match=pattern):
        core.MemoryBank(*args, **kwargs)


def test_bad_push_and_anchor_arguments():
    bank = core.MemoryBank(2, 2, 4, 8)
    with pytest.raises(ValueError, match=r"^frame_tokens: got shape \(1, 4, 8\), expected shape \(2, 4, 8\)"):
        bank.push(np.zeros((1, 4, 8), np.float32))
    with pytest.raises(TypeError, match=r"^frame_tokens: got a float64 array of shape \(2, 4, 8\)"):
        bank.push(np.zeros((2, 4, 8)))
    with pytest.raises(TypeError, match=r"^frame_tokens: got an object of type list"):
        bank.push([[[0.0] * 8] * 4] * 2)
    with pytest.raises(ValueError, match=r"^anchor: got shape \(4, 7\), expected shape \(4, 8\)"):
        bank.set_anchor(np.zeros((4, 7), np.float32))
    with pytest.raises(ValueError, match=r"^anchor: got shape \(3, 4, 8\), expected shape \(2, 4, 8\)"):
        bank.set_anchor(np.zeros((3, 4, 8), np.float32))
    with pytest.raises(ValueError, match=r"^anchor: got a float32 array of shape \(32,\)"):
        bank.set_anchor(np.zeros(32, np.float32))
    assert bank.frames_pushed == 0 and not bank.has_anchor  # failed calls change nothing
