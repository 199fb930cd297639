//! Which MCAP records the decoder parses, and a check of their length prefixes first: the
//! `mcap` parser reserves a string's or map's declared length before reading it, so a record of
//! a few bytes claiming a 4 GB string would make it reserve 4 GB. Every prefix must fit inside
//! its record.

use mcap::records::op;

/// Records the decoder needs; the rest (indexes, statistics, attachments, footer) are skipped
/// unparsed — the reader has already checked their framing and CRCs.
pub fn wanted(opcode: u8) -> bool {
    matches!(
        opcode,
        op::HEADER | op::SCHEMA | op::CHANNEL | op::MESSAGE | op::METADATA
    )
}

/// Whether every length prefix of a record of this opcode lies within `data`.
pub fn prefixes_fit(opcode: u8, data: &[u8]) -> bool {
    let mut c = Cursor(data);
    match opcode {
        op::HEADER => c.string() && c.string(),
        // id, name, encoding, data (u32-prefixed like a string).
        op::SCHEMA => c.skip(2) && c.string() && c.string() && c.string(),
        // id, schema id, topic, message encoding, metadata.
        op::CHANNEL => c.skip(4) && c.string() && c.string() && c.map(),
        op::METADATA => c.string() && c.map(),
        _ => true,
    }
}

struct Cursor<'a>(&'a [u8]);

impl Cursor<'_> {
    fn skip(&mut self, n: usize) -> bool {
        match self.0.get(n..) {
            Some(rest) => {
                self.0 = rest;
                true
            }
            None => false,
        }
    }

    fn len_prefix(&mut self) -> Option<usize> {
        let (head, rest) = self.0.split_first_chunk::<4>()?;
        let len = u32::from_le_bytes(*head) as usize;
        (len <= rest.len()).then(|| {
            self.0 = rest;
            len
        })
    }

    /// A u32 length and that many bytes.
    fn string(&mut self) -> bool {
        self.len_prefix().is_some_and(|len| self.skip(len))
    }

    /// A u32 byte length and, within it, key/value strings.
    fn map(&mut self) -> bool {
        let Some(len) = self.len_prefix() else {
            return false;
        };
        let mut inner = Cursor(&self.0[..len]);
        while !inner.0.is_empty() {
            if !(inner.string() && inner.string()) {
                return false;
            }
        }
        self.skip(len)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn string(s: &[u8]) -> Vec<u8> {
        let mut v = (s.len() as u32).to_le_bytes().to_vec();
        v.extend_from_slice(s);
        v
    }

    #[test]
    fn prefixes_past_the_record_are_caught() {
        let mut meta = string(b"warden.dataset");
        let entries = [string(b"k"), string(b"v")].concat();
        meta.extend_from_slice(&(entries.len() as u32).to_le_bytes());
        meta.extend_from_slice(&entries);
        assert!(prefixes_fit(op::METADATA, &meta));
        let mut huge = meta.clone();
        huge[..4].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(!prefixes_fit(op::METADATA, &huge));
        // An entry's string running past the map's byte length.
        let mut inner = meta.clone();
        let at = 4 + 14 + 4;
        inner[at..at + 4].copy_from_slice(&100u32.to_le_bytes());
        assert!(!prefixes_fit(op::METADATA, &inner));
        assert!(!prefixes_fit(op::METADATA, &meta[..meta.len() - 1]));
    }
}
