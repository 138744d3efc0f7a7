//! Checks of the length fields inside MCAP record bodies that the mcap crate trusts: its string
//! parser allocates the u32 length it reads before finding the body too short, so a hand-edited
//! string length made `parse_record` allocate 4 GiB. Every string (and string map) of a record is
//! checked against what remains of the record's body before the record is parsed, and so is every
//! array or map of fixed-size entries: the crate reads whole entries while it is inside the byte
//! length, so a length that is not a whole number of entries made it read on past the array, take
//! the next field from the wrong bytes and allocate 4 GiB there (found by fuzzing).

use mcap::records::op;

struct Body<'a> {
    b: &'a [u8],
    pos: usize,
}

impl Body<'_> {
    fn remaining(&self) -> usize {
        self.b.len() - self.pos
    }
    fn skip(&mut self, n: usize, what: &str) -> Result<(), String> {
        if n > self.remaining() {
            return Err(format!(
                "{what}: {n} bytes needed at byte {} of the {}-byte record body, {} remain",
                self.pos,
                self.b.len(),
                self.remaining()
            ));
        }
        self.pos += n;
        Ok(())
    }
    fn u32(&mut self, what: &str) -> Result<usize, String> {
        let at = self.pos;
        self.skip(4, what)?;
        Ok(u32::from_le_bytes(self.b[at..at + 4].try_into().unwrap()) as usize)
    }
    fn u64(&mut self, what: &str) -> Result<u64, String> {
        let at = self.pos;
        self.skip(8, what)?;
        Ok(u64::from_le_bytes(self.b[at..at + 8].try_into().unwrap()))
    }
    fn string(&mut self, what: &str) -> Result<(), String> {
        let n = self.u32(what)?;
        self.skip(n, what)
    }
    /// A byte-length-prefixed array (or integer map) of `entry`-byte entries.
    fn entries(&mut self, entry: usize, what: &str) -> Result<(), String> {
        let n = self.u32(what)?;
        if n % entry != 0 {
            return Err(format!(
                "{what}: {n} bytes at byte {} of the record body is not a whole number of {entry}-byte entries",
                self.pos - 4
            ));
        }
        self.skip(n, what)
    }
    fn string_map(&mut self, what: &str) -> Result<(), String> {
        let n = self.u32(what)?;
        let start = self.pos;
        self.skip(n, what)?;
        let end = self.pos;
        self.pos = start;
        while self.pos < end {
            self.string(what)?;
            self.string(what)?;
            if self.pos > end {
                return Err(format!("{what}: an entry runs past the map's {n} bytes"));
            }
        }
        Ok(())
    }
}

/// Checks the string lengths of one record body (opcode `opcode`). Err says which field and how
/// many bytes it claims against what remains.
pub(crate) fn check_record_body(opcode: u8, body: &[u8]) -> Result<(), String> {
    let mut b = Body { b: body, pos: 0 };
    match opcode {
        op::HEADER => {
            b.string("profile")?;
            b.string("library")
        }
        op::SCHEMA => {
            b.skip(2, "id")?;
            b.string("name")?;
            b.string("encoding")
        }
        op::CHANNEL => {
            b.skip(4, "id and schema id")?;
            b.string("topic")?;
            b.string("message encoding")?;
            b.string_map("metadata")
        }
        op::CHUNK => {
            b.skip(28, "times, size and CRC")?;
            b.string("compression")
        }
        op::CHUNK_INDEX => {
            b.skip(32, "times, offset and length")?;
            // (channel id u16, offset u64) entries.
            b.entries(10, "message index offsets")?;
            b.skip(8, "message index length")?;
            b.string("compression")
        }
        op::MESSAGE_INDEX => {
            b.skip(2, "channel id")?;
            // (log time u64, offset u64) entries.
            b.entries(16, "message index entries")
        }
        op::STATISTICS => {
            b.skip(42, "counts and times")?;
            // (channel id u16, count u64) entries.
            b.entries(10, "channel message counts")
        }
        op::ATTACHMENT => {
            // The mcap crate slices the data and the CRC after it without checking that the CRC's
            // 4 bytes are there (a body cut inside them panicked `vpd info`, found by fuzzing).
            b.skip(16, "times")?;
            b.string("name")?;
            b.string("media type")?;
            let n = b.u64("data length")?;
            b.skip(usize::try_from(n).unwrap_or(usize::MAX), "data")?;
            b.skip(4, "CRC")
        }
        op::ATTACHMENT_INDEX => {
            b.skip(40, "offset, length, times and size")?;
            b.string("name")?;
            b.string("media type")
        }
        op::METADATA => {
            b.string("name")?;
            b.string_map("metadata")
        }
        op::METADATA_INDEX => {
            b.skip(16, "offset and length")?;
            b.string("name")
        }
        _ => Ok(()),
    }
}

/// Walks the records of `data` (no magic) from `start` to `end`, checking each record's length
/// against what remains and its strings with [`check_record_body`]. Chunk contents are not
/// opened. Err names the byte offset.
pub(crate) fn check_records(data: &[u8], start: usize, end: usize) -> Result<(), String> {
    let mut pos = start;
    let end = end.min(data.len());
    while pos < end {
        if end - pos < 9 {
            return Err(format!(
                "offset {pos}: {} bytes left, a record header needs 9",
                end - pos
            ));
        }
        let opcode = data[pos];
        let len = u64::from_le_bytes(data[pos + 1..pos + 9].try_into().unwrap());
        let body = pos + 9;
        if len > (end - body) as u64 {
            return Err(format!(
                "offset {pos}: record (opcode 0x{opcode:02x}) declares {len} bytes but only {} remain",
                end - body
            ));
        }
        let next = body + len as usize;
        check_record_body(opcode, &data[body..next])
            .map_err(|e| format!("offset {pos}: record (opcode 0x{opcode:02x}): {e}"))?;
        pos = next;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_string_longer_than_the_body_is_refused() {
        let mut h = u32::MAX.to_le_bytes().to_vec();
        h.extend(b"abc");
        let e = check_record_body(op::HEADER, &h).unwrap_err();
        assert!(e.contains("profile") && e.contains("4294967295"), "{e}");
        let mut ok = 3u32.to_le_bytes().to_vec();
        ok.extend(b"abc");
        ok.extend(0u32.to_le_bytes());
        check_record_body(op::HEADER, &ok).unwrap();
        // A metadata map whose entry claims more than the map.
        let mut m = 0u32.to_le_bytes().to_vec();
        m.extend(8u32.to_le_bytes());
        m.extend(1u32.to_le_bytes());
        m.push(b'k');
        m.extend(100u32.to_le_bytes());
        assert!(check_record_body(op::METADATA, &m).is_err());
    }

    /// The fuzz find of 2026-12-22 (fuzz/artifacts/mcap_reader/oom-b448ef14...): a chunk index
    /// whose message index offsets claim 11 bytes. The crate read a second 10-byte entry past
    /// them and took 0xffffffff for the compression string's length.
    #[test]
    fn an_array_that_is_not_whole_entries_is_refused() {
        // A chunk index body: times, offset and length, the offsets map of `map` bytes, the
        // message index length, an empty compression string, then `tail`.
        let chunk_index = |map: u32, tail: &[u8]| {
            let mut b = vec![0u8; 32];
            b.extend(map.to_le_bytes());
            b.extend(vec![0u8; map as usize]);
            b.extend([0u8; 8]);
            b.extend(0u32.to_le_bytes());
            b.extend(tail);
            b
        };
        let e = check_record_body(op::CHUNK_INDEX, &chunk_index(11, &[0xff; 13])).unwrap_err();
        assert!(
            e.contains("message index offsets") && e.contains("10-byte"),
            "{e}"
        );
        // Ten bytes are one entry: fine.
        check_record_body(op::CHUNK_INDEX, &chunk_index(10, &[0; 16])).unwrap();
        let mut mi = 1u16.to_le_bytes().to_vec();
        mi.extend(17u32.to_le_bytes());
        mi.extend([0u8; 17]);
        assert!(check_record_body(op::MESSAGE_INDEX, &mi).is_err());
        let mut st = vec![0u8; 42];
        st.extend(3u32.to_le_bytes());
        st.extend([0u8; 3]);
        assert!(check_record_body(op::STATISTICS, &st).is_err());
        let mut st = vec![0u8; 42];
        st.extend(0u32.to_le_bytes());
        check_record_body(op::STATISTICS, &st).unwrap();
    }
}
