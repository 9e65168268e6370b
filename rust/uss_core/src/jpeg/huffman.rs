//! Huffman decoding of a sequential scan: the code tables and the bit reader over entropy-coded data.
//!
//! The reader is strict about where the data ends. Past the end of the scan (or at a restart marker) it
//! feeds zero bits, as every decoder must to look ahead, but it counts them: reading more than a few bytes
//! of them is an error at once, and `finish_interval` refuses an interval whose blocks took any of them.
//! So a scan that ends before its last block is an error, and a frame costs no more than its data.

use super::survey::HuffmanSpec;

/// Codes up to this many bits resolve with one table look-up; longer ones walk the canonical code ranges.
const FAST_BITS: u32 = 9;
/// Zero bytes the reader may invent past the data before giving up: its 8-byte look-ahead and then some.
const MAX_INVENTED_BYTES: u32 = 16;

pub(crate) struct HuffmanTable {
    fast: [u16; 1 << FAST_BITS], // (length << 8) | symbol for codes of <= FAST_BITS bits, 0 otherwise
    // For AC tables: (value << 16) | (run << 8) | bits, when a code and the value bits after it fit in
    // FAST_BITS bits together (most coefficients), so that one look-up yields the coefficient; 0 otherwise.
    fast_ac: [i32; 1 << FAST_BITS],
    max_code: [i32; 17], // max_code[l]: the largest code of length l, -1 if none
    offset: [i32; 17],   // symbol index of a code c of length l: c + offset[l]
    symbols: [u8; 256],
}

impl HuffmanTable {
    pub fn new(spec: &HuffmanSpec) -> Result<Self, String> {
        let mut table = HuffmanTable {
            fast: [0; 1 << FAST_BITS],
            fast_ac: [0; 1 << FAST_BITS],
            max_code: [-1; 17],
            offset: [0; 17],
            symbols: [0; 256],
        };
        table.symbols[..spec.symbols.len()].copy_from_slice(&spec.symbols);
        let mut code: i32 = 0;
        let mut index: i32 = 0;
        for length in 1..=16usize {
            let count = i32::from(spec.counts[length - 1]);
            table.offset[length] = index - code;
            for _ in 0..count {
                if code >= 1 << length {
                    return Err("a Huffman table with more codes than its lengths allow".into());
                }
                if length as u32 <= FAST_BITS {
                    let shift = FAST_BITS - length as u32;
                    let first = (code as usize) << shift;
                    let entry = ((length as u16) << 8) | u16::from(spec.symbols[index as usize]);
                    table.fast[first..first + (1 << shift)].fill(entry);
                }
                code += 1;
                index += 1;
            }
            if count > 0 {
                table.max_code[length] = code - 1;
            }
            code <<= 1;
        }
        for (peek, &entry) in table.fast.iter().enumerate() {
            let (length, symbol) = (u32::from(entry >> 8), entry as u8);
            let (run, size) = (i32::from(symbol >> 4), u32::from(symbol & 15));
            if entry == 0 || size == 0 || length + size > FAST_BITS {
                continue;
            }
            let raw = ((peek as u32) >> (FAST_BITS - length - size)) & ((1 << size) - 1);
            let value = extend(raw as i32, size);
            table.fast_ac[peek] = (value << 16) | (run << 8) | (length + size) as i32;
        }
        Ok(table)
    }
}

/// JPEG's EXTEND: `size` raw bits as a signed value (a leading 0 bit means negative).
#[inline]
fn extend(raw: i32, size: u32) -> i32 {
    if raw < 1 << (size - 1) {
        raw - (1 << size) + 1
    } else {
        raw
    }
}

/// Reads bits MSB-first from entropy-coded data, undoing byte stuffing (FF 00 -> FF).
pub(crate) struct BitReader<'a> {
    data: &'a [u8], // the scan's entropy-coded bytes; a marker (a restart or the end) stops the reader
    pos: usize,
    buffer: u64, // the next `bits` bits, left-aligned
    bits: u32,
    invented: u32, // zero bytes fed past a marker or the end of the data since the last restart
}

/// The error of a scan whose blocks run past its data.
pub(crate) const DATA_ENDS_EARLY: &str =
    "the scan ends before its last block (its entropy-coded data \
     runs out: a truncated stream, or a frame header claiming more pixels than the data holds)";

impl<'a> BitReader<'a> {
    pub fn new(data: &'a [u8]) -> Self {
        BitReader {
            data,
            pos: 0,
            buffer: 0,
            bits: 0,
            invented: 0,
        }
    }

    /// Top up the buffer to more than 56 bits.
    #[inline(always)]
    pub fn refill(&mut self) -> Result<(), &'static str> {
        if self.bits > 56 {
            return Ok(());
        }
        // Fast path: the next 8 bytes hold no 0xFF (so no stuffing and no marker); take what fits.
        if let Some(next) = self.data.get(self.pos..self.pos + 8) {
            let word = u64::from_be_bytes(next.try_into().unwrap_or([0xFF; 8]));
            let inverted = !word; // a 0xFF byte of `word` is a zero byte here
            let has_ff =
                inverted.wrapping_sub(0x0101_0101_0101_0101) & !inverted & 0x8080_8080_8080_8080;
            if has_ff == 0 {
                let take = (64 - self.bits) / 8; // >= 1 whole bytes
                self.buffer |= (word >> (64 - 8 * take)) << (64 - self.bits - 8 * take);
                self.pos += take as usize;
                self.bits += 8 * take;
                return Ok(());
            }
        }
        while self.bits <= 56 {
            let byte = match self.data.get(self.pos) {
                Some(&0xFF) if self.data.get(self.pos + 1) == Some(&0x00) => {
                    self.pos += 2;
                    0xFF
                }
                Some(&0xFF) | None => {
                    // A marker or the end: stay put and invent a zero byte.
                    self.invented += 1;
                    if self.invented > MAX_INVENTED_BYTES {
                        return Err(DATA_ENDS_EARLY);
                    }
                    0
                }
                Some(&byte) => {
                    self.pos += 1;
                    byte
                }
            };
            self.buffer |= u64::from(byte) << (56 - self.bits);
            self.bits += 8;
        }
        Ok(())
    }

    /// One Huffman symbol; needs at least 16 bits in the buffer.
    #[inline(always)]
    pub fn symbol(&mut self, table: &HuffmanTable) -> Result<u8, &'static str> {
        let entry = table.fast[(self.buffer >> (64 - FAST_BITS)) as usize];
        if entry != 0 {
            self.consume(u32::from(entry >> 8));
            return Ok(entry as u8);
        }
        let top = (self.buffer >> 48) as i32; // the next 16 bits
        for length in FAST_BITS as usize + 1..=16 {
            let code = top >> (16 - length);
            if code <= table.max_code[length] {
                self.consume(length as u32);
                let index = (code + table.offset[length]) as usize;
                return Ok(table.symbols[index & 0xFF]);
            }
        }
        Err("a bit sequence that no Huffman code matches (corrupt data)")
    }

    /// The next `size` bits (0..=16) as a signed coefficient value (JPEG's EXTEND); needs `size` bits.
    #[inline(always)]
    pub fn value(&mut self, size: u32) -> i32 {
        if size == 0 {
            return 0;
        }
        let raw = (self.buffer >> (64 - size)) as i32;
        self.consume(size);
        extend(raw, size)
    }

    /// One AC coefficient as (zero run, value) when its code and value resolve in one look-up.
    #[inline(always)]
    pub fn fast_coefficient(&mut self, table: &HuffmanTable) -> Option<(usize, i32)> {
        let entry = table.fast_ac[(self.buffer >> (64 - FAST_BITS)) as usize];
        if entry == 0 {
            return None;
        }
        self.consume((entry & 0xFF) as u32);
        Some((((entry >> 8) & 0xFF) as usize, entry >> 16))
    }

    #[inline(always)]
    pub fn bits(&self) -> u32 {
        self.bits
    }

    #[inline(always)]
    fn consume(&mut self, n: u32) {
        self.buffer <<= n;
        self.bits -= n;
    }

    /// End of a restart interval or of the scan: the blocks must not have read invented bits.
    pub fn finish_interval(&self) -> Result<(), &'static str> {
        if self.invented * 8 > self.bits {
            return Err(DATA_ENDS_EARLY);
        }
        Ok(())
    }

    /// Past restart marker RSTn, `n` = `expected`: drop the padding bits and read on after the marker.
    pub fn restart(&mut self, expected: u8) -> Result<(), String> {
        self.finish_interval()?;
        // Bytes the encoder should not have left before the marker are skipped, as libjpeg does.
        while self.pos < self.data.len()
            && !(self.data[self.pos] == 0xFF && self.data.get(self.pos + 1) != Some(&0x00))
        {
            self.pos += 1;
        }
        while self.data.get(self.pos + 1) == Some(&0xFF) {
            self.pos += 1; // fill bytes
        }
        match self.data.get(self.pos + 1) {
            Some(&marker) if marker == 0xD0 + expected => {}
            found => {
                return Err(format!(
                    "restart marker RST{expected} expected, found {}",
                    found.map_or("the end of the data".into(), |m| format!("FF {m:02X}"))
                ))
            }
        }
        self.pos += 2;
        self.buffer = 0;
        self.bits = 0;
        self.invented = 0;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(counts: &[(usize, u8)], symbols: &[u8]) -> HuffmanSpec {
        let mut c = [0u8; 16];
        for &(length, n) in counts {
            c[length - 1] = n;
        }
        HuffmanSpec {
            counts: c,
            symbols: symbols.to_vec(),
        }
    }

    #[test]
    fn canonical_codes_short_and_long_and_stuffing() {
        // Codes: 'a' = 0, 'b' = 10, 'c' = 110, 'd' = 1110_0000_000 (11 bits, past the fast table).
        let table = HuffmanTable::new(&spec(&[(1, 1), (2, 1), (3, 1), (11, 1)], b"abcd")).unwrap();
        // Bits: 0 | 10 | 110 | 11100000000 | 1111111 -> 0101 1011 | 1000 0000 | 0111 1111: 5B 80 7F, then a
        // stuffed FF 00 (one 0xFF data byte).
        let data = [0x5B, 0x80, 0x7F, 0xFF, 0x00];
        let mut reader = BitReader::new(&data);
        reader.refill().unwrap();
        let got: Vec<u8> = (0..4).map(|_| reader.symbol(&table).unwrap()).collect();
        assert_eq!(got, b"abcd");
        assert_eq!(reader.value(4), 15); // the padding ones read as a value: 1111 -> +15
        reader.finish_interval().unwrap();
        assert!(HuffmanTable::new(&spec(&[(1, 3)], b"xyz")).is_err()); // three 1-bit codes cannot be
    }

    #[test]
    fn reading_far_past_the_data_is_an_error() {
        let table = HuffmanTable::new(&spec(&[(1, 1)], b"z")).unwrap(); // '0' = 'z': zeros decode forever
        let data = [0x00, 0xFF, 0xD9];
        let mut reader = BitReader::new(&data);
        let mut result = Ok(());
        for _ in 0..1000 {
            result = reader.refill().map(|_| ());
            if result.is_err() {
                break;
            }
            reader.symbol(&table).unwrap();
        }
        assert_eq!(result, Err(DATA_ENDS_EARLY));
    }
}
