//! A walk over a JPEG's segments that decodes no pixel: the frame header, the tables in force at the
//! first scan, and where each scan's entropy-coded data lies.
//!
//! It serves two ends. The scaled decoder takes its tables from it. And every decode first checks that
//! each scan holds enough entropy-coded bytes for the blocks the frame header claims: a Huffman-coded
//! block costs at least one bit per code it must hold (two in a sequential scan: a DC code and an AC code,
//! one in a progressive DC scan), so a header patched to claim 4096x4096 over 10 KB of data is refused
//! here instead of being decoded, at great cost, into zero-filled garbage. The cost of any accepted frame
//! is thereby bounded by its real data.

use std::ops::Range;

use crate::error::{CoreError, Result};
use crate::preprocess::MAX_SIDE;

/// How the frame is coded (the start-of-frame marker); the decoders handle these three only.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Coding {
    Baseline,    // SOF0
    Extended,    // SOF1: sequential, 8- or 12-bit, up to 4 tables of each kind
    Progressive, // SOF2
}

#[derive(Debug, Clone, Copy)]
pub(crate) struct Component {
    pub id: u8,
    pub h: usize, // horizontal sampling factor, 1..=4
    pub v: usize, // vertical sampling factor, 1..=4
    pub quant: usize,
}

#[derive(Debug, Clone)]
pub(crate) struct Frame {
    pub coding: Coding,
    pub precision: u8,
    pub height: usize,
    pub width: usize,
    pub components: Vec<Component>,
    pub h_max: usize,
    pub v_max: usize,
}

impl Frame {
    /// Blocks of component `c` when coded alone (a non-interleaved scan): its sample grid in 8x8 blocks.
    pub fn blocks_of(&self, c: usize) -> usize {
        let comp = &self.components[c];
        let w = (self.width * comp.h).div_ceil(self.h_max);
        let h = (self.height * comp.v).div_ceil(self.v_max);
        w.div_ceil(8) * h.div_ceil(8)
    }
}

/// A Huffman table as the DHT segment gives it: how many codes of each length 1..=16, then the symbols.
#[derive(Debug, Clone)]
pub(crate) struct HuffmanSpec {
    pub counts: [u8; 16],
    pub symbols: Vec<u8>,
}

#[derive(Debug, Clone)]
pub(crate) struct ScanComponent {
    pub index: usize, // into Frame::components
    pub dc_table: usize,
    pub ac_table: usize,
}

#[derive(Debug, Clone)]
pub(crate) struct Scan {
    pub components: Vec<ScanComponent>,
    pub spectral_start: u8,
    pub approximation_high: u8,
    pub restart_interval: usize, // MCUs per restart interval, 0 = none
    pub data: Range<usize>,      // entropy-coded bytes in the stream, restart markers included
    pub data_bytes: usize,       // the same without the restart markers
}

/// The tables in force when a scan starts.
#[derive(Debug, Clone, Default)]
pub(crate) struct Tables {
    pub quant: [Option<[u16; 64]>; 4], // zig-zag order, as stored
    pub dc: [Option<HuffmanSpec>; 4],
    pub ac: [Option<HuffmanSpec>; 4],
}

#[derive(Debug, Clone)]
pub(crate) struct Survey {
    pub frame: Frame,
    pub scans: Vec<Scan>,
    pub first_scan_tables: Tables,
    pub adobe_transform: Option<u8>, // APP14 "Adobe" colour transform: 0 = none (RGB/CMYK), 1 = YCbCr
}

impl Survey {
    /// Walk `data`'s segments and check that its scans can hold the blocks its frame claims; `arg` names
    /// the stream in errors.
    pub fn read(arg: &str, data: &[u8]) -> Result<Survey> {
        let survey = Walker::new(arg, data).walk()?;
        survey.check_data_covers_blocks(arg)?;
        Ok(survey)
    }

    fn check_data_covers_blocks(&self, arg: &str) -> Result<()> {
        let frame = &self.frame;
        let mut coded = vec![false; frame.components.len()];
        for (i, scan) in self.scans.iter().enumerate() {
            // Fewest bits a block can take: every Huffman code is at least one bit long.
            let bits_per_block = match (frame.coding, scan.spectral_start) {
                (Coding::Progressive, 0) => 1, // a DC code, or the one refinement bit
                (Coding::Progressive, _) => 0, // one end-of-band run can cover 32767 blocks
                _ => 2,                        // a DC code and at least one AC code
            };
            if bits_per_block == 0 {
                continue;
            }
            let blocks: usize = scan
                .components
                .iter()
                .map(|c| frame.blocks_of(c.index))
                .sum();
            let needed = (blocks * bits_per_block).div_ceil(8);
            if scan.data_bytes < needed {
                return Err(CoreError::decode(
                    arg,
                    format!(
                        "scan {i} ends before its last block: the frame header claims {}x{} pixels, \
                         whose {blocks} blocks need at least {needed} bytes of entropy-coded data, and \
                         the scan holds {}",
                        frame.width, frame.height, scan.data_bytes
                    ),
                ));
            }
            if frame.coding != Coding::Progressive || scan.approximation_high == 0 {
                for c in &scan.components {
                    coded[c.index] = true;
                }
            }
        }
        if let Some(c) = coded.iter().position(|done| !done) {
            return Err(CoreError::decode(
                arg,
                format!(
                    "component {} of the frame is never coded (no scan carries its DC coefficients)",
                    frame.components[c].id
                ),
            ));
        }
        Ok(())
    }
}

const SOI: u8 = 0xD8;
const EOI: u8 = 0xD9;
const SOS: u8 = 0xDA;
const DQT: u8 = 0xDB;
const DHT: u8 = 0xC4;
const DRI: u8 = 0xDD;
const APP14: u8 = 0xEE;

struct Walker<'a> {
    arg: &'a str,
    data: &'a [u8],
    pos: usize,
    frame: Option<Frame>,
    scans: Vec<Scan>,
    tables: Tables,
    first_scan_tables: Option<Tables>,
    restart_interval: usize,
    adobe_transform: Option<u8>,
}

impl<'a> Walker<'a> {
    fn new(arg: &'a str, data: &'a [u8]) -> Self {
        Walker {
            arg,
            data,
            pos: 2,
            frame: None,
            scans: Vec::new(),
            tables: Tables::default(),
            first_scan_tables: None,
            restart_interval: 0,
            adobe_transform: None,
        }
    }

    fn error(&self, message: impl Into<String>) -> CoreError {
        CoreError::decode(self.arg, message)
    }

    fn walk(mut self) -> Result<Survey> {
        if !self.data.starts_with(&[0xFF, SOI]) {
            return Err(self.error("no start-of-image marker (FF D8)"));
        }
        while let Some(marker) = self.next_marker()? {
            match marker {
                EOI => break,
                0x01 | 0xD0..=0xD7 | SOI => continue, // markers without a segment; stray ones are harmless
                _ => {}
            }
            let body = self.segment(marker)?;
            match marker {
                0xC0..=0xC2 => self.frame_header(marker, body)?,
                0xC3 | 0xC5..=0xC7 | 0xC9..=0xCB | 0xCD..=0xCF => {
                    return Err(self.error(format!(
                        "a frame coded with start-of-frame marker FF {marker:02X} (lossless, hierarchical \
                         or arithmetic coding); expected a baseline, extended or progressive Huffman JPEG"
                    )));
                }
                DHT => self.huffman_tables(body)?,
                DQT => self.quant_tables(body)?,
                DRI => {
                    let interval = self.bytes(body, 0, 2)?;
                    self.restart_interval =
                        usize::from(u16::from_be_bytes([interval[0], interval[1]]));
                }
                APP14 if body.starts_with(b"Adobe") && body.len() >= 12 => {
                    self.adobe_transform = Some(body[11]);
                }
                SOS => self.scan(body)?,
                _ => {} // APPn, COM and the like carry nothing the decoders need
            }
        }
        let frame = self
            .frame
            .ok_or_else(|| CoreError::decode(self.arg, "no frame header"))?;
        if self.scans.is_empty() {
            return Err(CoreError::decode(
                self.arg,
                "no scan (no start-of-scan marker)",
            ));
        }
        Ok(Survey {
            frame,
            scans: self.scans,
            first_scan_tables: self.first_scan_tables.unwrap_or_default(),
            adobe_transform: self.adobe_transform,
        })
    }

    /// The next marker code (fill bytes skipped), or None at the end of the data.
    fn next_marker(&mut self) -> Result<Option<u8>> {
        let data = self.data;
        if self.pos >= data.len() {
            return Ok(None);
        }
        if data[self.pos] != 0xFF {
            return Err(self.error(format!(
                "byte {} is 0x{:02X} where a marker (FF xx) was expected",
                self.pos, data[self.pos]
            )));
        }
        while self.pos < data.len() && data[self.pos] == 0xFF {
            self.pos += 1;
        }
        let Some(&marker) = data.get(self.pos) else {
            return Ok(None);
        };
        self.pos += 1;
        Ok(Some(marker))
    }

    /// The body of the segment that starts at `self.pos` (after its marker), and move past it.
    fn segment(&mut self, marker: u8) -> Result<&'a [u8]> {
        let data = self.data;
        let start = self.pos;
        let length = match data.get(start..start + 2) {
            Some(&[hi, lo]) => usize::from(u16::from_be_bytes([hi, lo])),
            _ => 0,
        };
        if length < 2 || start + length > data.len() {
            return Err(self.error(format!(
                "the segment of marker FF {marker:02X} at byte {} runs past the end of the data",
                start - 1
            )));
        }
        self.pos = start + length;
        Ok(&data[start + 2..start + length])
    }

    fn bytes<'b>(&self, body: &'b [u8], at: usize, len: usize) -> Result<&'b [u8]> {
        body.get(at..at + len)
            .ok_or_else(|| self.error("a header segment is shorter than its fields"))
    }

    fn frame_header(&mut self, marker: u8, body: &[u8]) -> Result<()> {
        if self.frame.is_some() {
            return Err(self.error("a second frame header (only single-frame JPEGs are decoded)"));
        }
        let head = self.bytes(body, 0, 6)?;
        let precision = head[0];
        let height = usize::from(u16::from_be_bytes([head[1], head[2]]));
        let width = usize::from(u16::from_be_bytes([head[3], head[4]]));
        let count = usize::from(head[5]);
        if height == 0 || width == 0 {
            return Err(self.error(format!("image of {width}x{height} pixels")));
        }
        if height > MAX_SIDE || width > MAX_SIDE {
            return Err(self.error(format!(
                "image of {width}x{height} pixels; the largest side accepted is {MAX_SIDE}"
            )));
        }
        if !matches!(count, 1 | 3 | 4) || body.len() != 6 + 3 * count {
            return Err(self.error(format!(
                "a frame header with {count} components in {} bytes; expected 1, 3 or 4 components",
                body.len()
            )));
        }
        let mut components = Vec::with_capacity(count);
        for spec in body[6..].chunks_exact(3) {
            let (h, v, quant) = (
                usize::from(spec[1] >> 4),
                usize::from(spec[1] & 15),
                spec[2],
            );
            if !(1..=4).contains(&h) || !(1..=4).contains(&v) || quant > 3 {
                return Err(self.error(format!(
                    "component {} has sampling factors {h}x{v} and quantisation table {quant}; \
                     expected factors 1..=4 and a table 0..=3",
                    spec[0]
                )));
            }
            components.push(Component {
                id: spec[0],
                h,
                v,
                quant: usize::from(quant),
            });
        }
        let h_max = components.iter().map(|c| c.h).max().unwrap_or(1);
        let v_max = components.iter().map(|c| c.v).max().unwrap_or(1);
        let coding = match marker {
            0xC0 => Coding::Baseline,
            0xC1 => Coding::Extended,
            _ => Coding::Progressive,
        };
        self.frame = Some(Frame {
            coding,
            precision,
            height,
            width,
            components,
            h_max,
            v_max,
        });
        Ok(())
    }

    fn huffman_tables(&mut self, mut body: &[u8]) -> Result<()> {
        while !body.is_empty() {
            let head = self.bytes(body, 0, 17)?;
            let (class, slot) = (head[0] >> 4, usize::from(head[0] & 15));
            let mut counts = [0u8; 16];
            counts.copy_from_slice(&head[1..17]);
            let total: usize = counts.iter().map(|&n| usize::from(n)).sum();
            if class > 1 || slot > 3 || total > 256 {
                return Err(self.error(format!(
                    "a Huffman table of class {class}, slot {slot} with {total} codes; expected \
                     class 0 or 1, slot 0..=3, at most 256 codes"
                )));
            }
            let symbols = self.bytes(body, 17, total)?.to_vec();
            let spec = Some(HuffmanSpec { counts, symbols });
            if class == 0 {
                self.tables.dc[slot] = spec;
            } else {
                self.tables.ac[slot] = spec;
            }
            body = &body[17 + total..];
        }
        Ok(())
    }

    fn quant_tables(&mut self, mut body: &[u8]) -> Result<()> {
        while !body.is_empty() {
            let (wide, slot) = (body[0] >> 4, usize::from(body[0] & 15));
            if wide > 1 || slot > 3 {
                return Err(self.error(format!(
                    "a quantisation table of precision {wide}, slot {slot}; expected 0 or 1, slot 0..=3"
                )));
            }
            let size = if wide == 1 { 128 } else { 64 };
            let values = self.bytes(body, 1, size)?;
            let mut table = [0u16; 64];
            for (k, entry) in table.iter_mut().enumerate() {
                *entry = if wide == 1 {
                    u16::from_be_bytes([values[2 * k], values[2 * k + 1]])
                } else {
                    u16::from(values[k])
                };
            }
            self.tables.quant[slot] = Some(table);
            body = &body[1 + size..];
        }
        Ok(())
    }

    fn scan(&mut self, body: &[u8]) -> Result<()> {
        let Some(frame) = &self.frame else {
            return Err(self.error("a scan before the frame header"));
        };
        let count = usize::from(self.bytes(body, 0, 1)?[0]);
        if !(1..=4).contains(&count) || body.len() != 4 + 2 * count {
            return Err(self.error(format!(
                "a scan header with {count} components in {} bytes",
                body.len()
            )));
        }
        let mut components = Vec::with_capacity(count);
        for spec in body[1..1 + 2 * count].chunks_exact(2) {
            let index = frame
                .components
                .iter()
                .position(|c| c.id == spec[0])
                .ok_or_else(|| {
                    self.error(format!(
                        "a scan of component {}, which the frame lacks",
                        spec[0]
                    ))
                })?;
            let (dc_table, ac_table) = (usize::from(spec[1] >> 4), usize::from(spec[1] & 15));
            if dc_table > 3 || ac_table > 3 {
                return Err(self.error("a scan names a Huffman table beyond slot 3"));
            }
            components.push(ScanComponent {
                index,
                dc_table,
                ac_table,
            });
        }
        let tail = &body[1 + 2 * count..];
        let (start, end_bytes) = self.entropy_data();
        if self.first_scan_tables.is_none() {
            self.first_scan_tables = Some(self.tables.clone());
        }
        self.scans.push(Scan {
            components,
            spectral_start: tail[0],
            approximation_high: tail[2] >> 4,
            restart_interval: self.restart_interval,
            data: start..self.pos,
            data_bytes: end_bytes,
        });
        Ok(())
    }

    /// Move past the entropy-coded data that follows a scan header, up to the next marker other than a
    /// restart marker; return where it started and its length without the restart markers.
    fn entropy_data(&mut self) -> (usize, usize) {
        let data = self.data;
        let start = self.pos;
        let mut restart_bytes = 0;
        let mut i = start;
        while let Some(offset) = data[i..].iter().position(|&b| b == 0xFF) {
            let marker_at = i + offset;
            let mut j = marker_at + 1;
            while j < data.len() && data[j] == 0xFF {
                j += 1; // fill bytes before a marker
            }
            match data.get(j) {
                Some(0x00) => i = j + 1, // a stuffed 0xFF data byte
                Some(0xD0..=0xD7) => {
                    restart_bytes += j + 1 - marker_at;
                    i = j + 1;
                }
                _ => {
                    self.pos = marker_at;
                    return (start, marker_at - start - restart_bytes);
                }
            }
        }
        self.pos = data.len();
        (start, data.len() - start - restart_bytes)
    }
}
