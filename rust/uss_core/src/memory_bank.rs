//! Per-session memory bank: a ring buffer of past frame tokens plus a persistent anchor slot.
//!
//! Dims: v views, s = length + 1 slots, p tokens per view, c channels.
//! Storage is [v, s, p, c] in C order, exactly the step graph's `memory` input without its batch axis
//! (uss_serve/model_config.py): ring slots 0..length-1, the anchor (mask prompt) in slot s-1. A push
//! overwrites the oldest ring slot in place, so the storage can be handed to ONNX Runtime as it lies;
//! attention over memory is order-free given each slot's age, which is why no reordering copy is needed.
//!
//! Age convention (frames, f32 [s]): ages are read at the time of a step, before that step's push.
//! A ring slot written by push number n (1-based, counted since construction or `reset`) has age
//! `frames_pushed - n + 1`, so the slot of the latest push has age 1. The anchor has age
//! `frames_pushed - frames_pushed_at_set_anchor + 1`: set it right after pushing the prompted frame and
//! the anchor and that frame's slot carry the same age. Slots not (yet) written have age 0 and are
//! invalid; the anchor is valid only between `set_anchor` and `clear_anchor`/`reset`.

use half::f16;
use half::slice::HalfFloatSliceExt;
use ndarray::{ArrayView2, Axis};

use crate::error::{shape_str, CoreError, Result};

/// Largest accepted memory length, views, tokens or channels: beyond any configuration, small enough to
/// keep the storage size arithmetic far from overflow.
pub const MAX_DIM: usize = 1 << 20;

/// Storage element types of the bank.
pub trait BankElement: Copy + Default + Send + Sync + 'static {
    /// numpy's name of the dtype, for error messages.
    const DTYPE: &'static str;
    fn fill_from_f32(dst: &mut [Self], src: &[f32]);
    fn fill_from_f16(dst: &mut [Self], src: &[f16]);
}

impl BankElement for f32 {
    const DTYPE: &'static str = "float32";
    fn fill_from_f32(dst: &mut [Self], src: &[f32]) {
        dst.copy_from_slice(src);
    }
    fn fill_from_f16(dst: &mut [Self], src: &[f16]) {
        src.convert_to_f32_slice(dst);
    }
}

impl BankElement for f16 {
    const DTYPE: &'static str = "float16";
    fn fill_from_f32(dst: &mut [Self], src: &[f32]) {
        dst.convert_from_f32_slice(src);
    }
    fn fill_from_f16(dst: &mut [Self], src: &[f16]) {
        dst.copy_from_slice(src);
    }
}

/// Tokens handed to the bank, in either float width; `D` is the ndarray dimension.
#[derive(Debug, Clone, Copy)]
pub enum Tokens<'a, D: ndarray::Dimension> {
    F32(ndarray::ArrayView<'a, f32, D>),
    F16(ndarray::ArrayView<'a, f16, D>),
}

impl<D: ndarray::Dimension> Tokens<'_, D> {
    fn shape(&self) -> &[usize] {
        match self {
            Tokens::F32(a) => a.shape(),
            Tokens::F16(a) => a.shape(),
        }
    }
}

/// The ring buffer and its bookkeeping. Not synchronised: the binding puts it behind a lock.
#[derive(Debug)]
pub struct MemoryBank<T: BankElement> {
    views: usize,
    length: usize,
    tokens: usize,
    channels: usize,
    storage: Vec<T>, // [v, s, p, c]; never reallocated, so views of it stay valid
    written_at: Vec<u64>, // [length]: push number that last wrote each ring slot, 0 = never
    anchor_at: Option<u64>,
    pushed: u64, // frames pushed since construction or reset
}

impl<T: BankElement> MemoryBank<T> {
    pub fn new(views: usize, length: usize, tokens: usize, channels: usize) -> Result<Self> {
        for (name, value, min) in [
            ("views", views, 1),
            ("length", length, 0),
            ("tokens", tokens, 1),
            ("channels", channels, 1),
        ] {
            if !(min..=MAX_DIM).contains(&value) {
                return Err(CoreError::value(
                    name,
                    value.to_string(),
                    format!("an integer in [{min}, {MAX_DIM}]"),
                ));
            }
        }
        let too_big = |why: String| {
            CoreError::value(
                "views * (length + 1) * tokens * channels",
                format!(
                    "{views} * {} * {tokens} * {channels} elements of {}",
                    length + 1,
                    T::DTYPE
                ),
                format!("a storage that can be allocated ({why})"),
            )
        };
        let elements = [views, length + 1, tokens, channels]
            .iter()
            .try_fold(1usize, |acc, &d| acc.checked_mul(d))
            .ok_or_else(|| too_big("size overflows".into()))?;
        // try_reserve: a failed allocation must come back as an error, not abort the server process.
        let mut storage = Vec::new();
        storage
            .try_reserve_exact(elements)
            .map_err(|e| too_big(e.to_string()))?;
        storage.resize(elements, T::default());
        Ok(MemoryBank {
            views,
            length,
            tokens,
            channels,
            storage,
            written_at: vec![0; length],
            anchor_at: None,
            pushed: 0,
        })
    }

    pub fn views(&self) -> usize {
        self.views
    }
    pub fn length(&self) -> usize {
        self.length
    }
    pub fn tokens(&self) -> usize {
        self.tokens
    }
    pub fn channels(&self) -> usize {
        self.channels
    }
    /// s = length + 1 (the anchor slot is last).
    pub fn slots(&self) -> usize {
        self.length + 1
    }
    /// Storage shape [v, s, p, c].
    pub fn shape(&self) -> [usize; 4] {
        [self.views, self.slots(), self.tokens, self.channels]
    }
    /// Frames pushed since construction or the last reset.
    pub fn frames_pushed(&self) -> u64 {
        self.pushed
    }
    /// Ring slots holding a frame: min(frames_pushed, length).
    pub fn filled(&self) -> usize {
        self.written_at.iter().filter(|&&n| n > 0).count()
    }
    pub fn has_anchor(&self) -> bool {
        self.anchor_at.is_some()
    }

    /// The storage [v, s, p, c] in C order.
    pub fn storage(&self) -> &[T] {
        &self.storage
    }

    /// Write one frame of all views ([v, p, c]) over the oldest ring slot.
    pub fn push(&mut self, frame: Tokens<'_, ndarray::Ix3>) -> Result<()> {
        self.check_shape(
            "frame_tokens",
            frame.shape(),
            &[self.views, self.tokens, self.channels],
            "(views, tokens, channels)",
        )?;
        self.pushed += 1;
        if self.length == 0 {
            return Ok(()); // no ring: only the count moves (the anchor ages)
        }
        let slot = ((self.pushed - 1) % self.length as u64) as usize;
        self.written_at[slot] = self.pushed;
        for v in 0..self.views {
            self.write_slot(v, slot, view_of(&frame, v));
        }
        Ok(())
    }

    /// Store the anchor: [p, c] (copied into every view's anchor slot) or [v, p, c].
    pub fn set_anchor_shared(&mut self, anchor: Tokens<'_, ndarray::Ix2>) -> Result<()> {
        self.check_shape(
            "anchor",
            anchor.shape(),
            &[self.tokens, self.channels],
            "(tokens, channels) or (views, tokens, channels)",
        )?;
        for v in 0..self.views {
            self.write_slot(v, self.length, anchor);
        }
        self.anchor_at = Some(self.pushed);
        Ok(())
    }

    /// Store a per-view anchor [v, p, c].
    pub fn set_anchor(&mut self, anchor: Tokens<'_, ndarray::Ix3>) -> Result<()> {
        self.check_shape(
            "anchor",
            anchor.shape(),
            &[self.views, self.tokens, self.channels],
            "(tokens, channels) or (views, tokens, channels)",
        )?;
        for v in 0..self.views {
            self.write_slot(v, self.length, view_of(&anchor, v));
        }
        self.anchor_at = Some(self.pushed);
        Ok(())
    }

    /// Mark the anchor slot invalid (its contents stay until overwritten).
    pub fn clear_anchor(&mut self) {
        self.anchor_at = None;
    }

    /// Forget every frame and the anchor, and zero the storage so nothing of the previous session shows.
    pub fn reset(&mut self) {
        self.storage.fill(T::default());
        self.written_at.fill(0);
        self.anchor_at = None;
        self.pushed = 0;
    }

    /// Per-slot ages in frames (see the module docs), into `out` [s].
    pub fn ages_into(&self, out: &mut [f32]) {
        let age = |written: u64| (self.pushed - written + 1) as f32;
        for (a, &n) in out.iter_mut().zip(&self.written_at) {
            *a = if n > 0 { age(n) } else { 0.0 };
        }
        out[self.length] = self.anchor_at.map_or(0.0, age);
    }

    /// Per-slot validity, into `out` [s].
    pub fn valid_into(&self, out: &mut [bool]) {
        for (v, &n) in out.iter_mut().zip(&self.written_at) {
            *v = n > 0;
        }
        out[self.length] = self.anchor_at.is_some();
    }

    fn check_shape(&self, arg: &str, got: &[usize], expected: &[usize], names: &str) -> Result<()> {
        if got != expected {
            return Err(CoreError::value(
                arg,
                format!("shape {}", shape_str(got)),
                format!("shape {} = {names}", shape_str(expected)),
            ));
        }
        Ok(())
    }

    /// Copy `src` ([p, c]) into storage[v, slot].
    fn write_slot(&mut self, v: usize, slot: usize, src: Tokens<'_, ndarray::Ix2>) {
        let block = self.tokens * self.channels;
        let start = (v * self.slots() + slot) * block;
        let dst = &mut self.storage[start..start + block];
        match src {
            Tokens::F32(a) => fill(dst, a, T::fill_from_f32),
            Tokens::F16(a) => fill(dst, a, T::fill_from_f16),
        }
    }
}

fn view_of<'a>(frame: &Tokens<'a, ndarray::Ix3>, v: usize) -> Tokens<'a, ndarray::Ix2> {
    match frame {
        Tokens::F32(a) => Tokens::F32((*a).index_axis_move(Axis(0), v)),
        Tokens::F16(a) => Tokens::F16((*a).index_axis_move(Axis(0), v)),
    }
}

fn fill<S: Copy, T>(dst: &mut [T], src: ArrayView2<'_, S>, convert: fn(&mut [T], &[S])) {
    match src.as_slice() {
        Some(s) => convert(dst, s),
        None => convert(dst, &src.iter().copied().collect::<Vec<S>>()), // strided source: one gather
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array3;

    fn frame(v: usize, p: usize, c: usize, value: f32) -> Array3<f32> {
        Array3::from_elem((v, p, c), value)
    }

    fn slot_values(bank: &MemoryBank<f32>) -> Vec<f32> {
        // first element of each slot of view 0
        let block = bank.tokens() * bank.channels();
        (0..bank.slots())
            .map(|s| bank.storage()[s * block])
            .collect()
    }

    #[test]
    fn ring_overwrites_oldest_and_ages_count_frames() {
        let mut bank = MemoryBank::<f32>::new(2, 3, 4, 2).unwrap();
        assert_eq!(bank.shape(), [2, 4, 4, 2]);
        let (mut ages, mut valid) = (vec![0f32; 4], vec![false; 4]);
        bank.valid_into(&mut valid);
        assert_eq!(valid, [false; 4]);
        for i in 1..=4 {
            bank.push(Tokens::F32(frame(2, 4, 2, i as f32).view()))
                .unwrap();
        }
        assert_eq!(slot_values(&bank), [4.0, 2.0, 3.0, 0.0]);
        bank.ages_into(&mut ages);
        assert_eq!(ages, [1.0, 3.0, 2.0, 0.0]);
        bank.set_anchor_shared(Tokens::F32(ndarray::Array2::from_elem((4, 2), 9.0).view()))
            .unwrap();
        bank.push(Tokens::F32(frame(2, 4, 2, 5.0).view())).unwrap();
        bank.ages_into(&mut ages);
        bank.valid_into(&mut valid);
        assert_eq!(ages, [2.0, 1.0, 3.0, 2.0]);
        assert_eq!(valid, [true; 4]);
        assert_eq!(slot_values(&bank), [4.0, 5.0, 3.0, 9.0]);
        // view 1's anchor got the same shared tokens
        assert_eq!(bank.storage()[(4 + 3) * 8], 9.0);
        bank.reset();
        assert_eq!(
            (bank.frames_pushed(), bank.filled(), bank.has_anchor()),
            (0, 0, false)
        );
        assert!(bank.storage().iter().all(|&x| x == 0.0));
    }

    #[test]
    fn length_zero_keeps_only_the_anchor() {
        let mut bank = MemoryBank::<f16>::new(1, 0, 2, 2).unwrap();
        let anchor = Array3::from_elem((1, 2, 2), 0.5f32);
        bank.set_anchor(Tokens::F32(anchor.view())).unwrap();
        bank.push(Tokens::F32(frame(1, 2, 2, 1.0).view())).unwrap();
        let (mut ages, mut valid) = (vec![0f32; 1], vec![false; 1]);
        bank.ages_into(&mut ages);
        bank.valid_into(&mut valid);
        assert_eq!((ages[0], valid[0], bank.frames_pushed()), (2.0, true, 1));
        assert!(bank.storage().iter().all(|&x| x == f16::from_f32(0.5)));
        bank.clear_anchor();
        bank.valid_into(&mut valid);
        assert!(!valid[0]);
    }

    #[test]
    fn strided_and_half_inputs_are_converted() {
        let mut bank = MemoryBank::<f32>::new(1, 1, 2, 3).unwrap();
        let t = Array3::from_shape_fn((1, 3, 2), |(_, c, p)| (10 * p + c) as f32);
        let strided = t.view().permuted_axes([0, 2, 1]); // [1, p=2, c=3], not C-contiguous
        bank.push(Tokens::F32(strided)).unwrap();
        assert_eq!(&bank.storage()[..6], [0.0, 1.0, 2.0, 10.0, 11.0, 12.0]);
        let h = Array3::from_elem((1, 2, 3), f16::from_f32(0.25));
        bank.push(Tokens::F16(h.view())).unwrap();
        assert_eq!(&bank.storage()[..6], [0.25; 6]);
    }

    #[test]
    fn bad_shapes_are_named() {
        let mut bank = MemoryBank::<f32>::new(2, 2, 4, 8).unwrap();
        let e = bank
            .push(Tokens::F32(frame(1, 4, 8, 0.0).view()))
            .unwrap_err()
            .to_string();
        assert_eq!(e, "frame_tokens: got shape (1, 4, 8), expected shape (2, 4, 8) = (views, tokens, channels)");
        let a = ndarray::Array2::<f32>::zeros((4, 7));
        assert!(bank
            .set_anchor_shared(Tokens::F32(a.view()))
            .unwrap_err()
            .to_string()
            .starts_with("anchor: got shape (4, 7)"));
        assert_eq!(bank.frames_pushed(), 0);
        assert!(MemoryBank::<f32>::new(0, 2, 4, 8)
            .unwrap_err()
            .to_string()
            .starts_with("views: got 0"));
        assert!(MemoryBank::<f32>::new(1, 2, MAX_DIM, MAX_DIM).is_err());
    }
}
