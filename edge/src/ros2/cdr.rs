//! CDR, the wire format of ROS 2 messages (`rmw_zenoh` payloads and ROS 2 bags alike): a 4-byte
//! encapsulation header (`00 01` little endian or `00 00` big endian, then two option bytes),
//! then the fields in order, each primitive aligned to its own size counted from the end of
//! the header. Strings are a `u32` length that counts a closing NUL, then the bytes; sequences a
//! `u32` count, then the elements; fixed arrays just the elements.

/// Why a CDR payload could not be read. Every variant names the field and the byte offset.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum CdrError {
    #[error("CDR payload of {len} bytes has no 4-byte encapsulation header")]
    NoHeader { len: usize },
    #[error(
        "CDR encapsulation {id:02x?} is not plain CDR (00 00 big endian or 00 01 little endian)"
    )]
    Encapsulation { id: [u8; 2] },
    #[error("truncated CDR: {what} needs {need} bytes at offset {offset}, {have} left")]
    Truncated {
        what: &'static str,
        offset: usize,
        need: usize,
        have: usize,
    },
    #[error("CDR {what} at offset {offset}: {detail}")]
    Invalid {
        what: &'static str,
        offset: usize,
        detail: String,
    },
}

/// Reads the fields of one CDR payload in order.
#[derive(Debug)]
pub struct CdrReader<'a> {
    body: &'a [u8],
    pos: usize,
    little: bool,
}

impl<'a> CdrReader<'a> {
    /// A reader after the payload's encapsulation header.
    pub fn new(payload: &'a [u8]) -> Result<Self, CdrError> {
        if payload.len() < 4 {
            return Err(CdrError::NoHeader { len: payload.len() });
        }
        let little = match [payload[0], payload[1]] {
            [0, 1] => true,
            [0, 0] => false,
            id => return Err(CdrError::Encapsulation { id }),
        };
        Ok(Self {
            body: &payload[4..],
            pos: 0,
            little,
        })
    }

    /// Offset in the body (after the header).
    pub fn position(&self) -> usize {
        self.pos
    }

    fn take(&mut self, what: &'static str, n: usize, align: usize) -> Result<&'a [u8], CdrError> {
        let start = self.pos.next_multiple_of(align);
        let have = self.body.len().saturating_sub(start);
        if have < n {
            return Err(CdrError::Truncated {
                what,
                offset: start,
                need: n,
                have,
            });
        }
        self.pos = start + n;
        Ok(&self.body[start..start + n])
    }

    pub fn u8(&mut self, what: &'static str) -> Result<u8, CdrError> {
        Ok(self.take(what, 1, 1)?[0])
    }

    pub fn bool(&mut self, what: &'static str) -> Result<bool, CdrError> {
        Ok(self.u8(what)? != 0)
    }

    pub fn u32(&mut self, what: &'static str) -> Result<u32, CdrError> {
        let b: [u8; 4] = self.take(what, 4, 4)?.try_into().expect("4 bytes");
        Ok(if self.little {
            u32::from_le_bytes(b)
        } else {
            u32::from_be_bytes(b)
        })
    }

    pub fn i32(&mut self, what: &'static str) -> Result<i32, CdrError> {
        Ok(self.u32(what)? as i32)
    }

    pub fn f64(&mut self, what: &'static str) -> Result<f64, CdrError> {
        let b: [u8; 8] = self.take(what, 8, 8)?.try_into().expect("8 bytes");
        Ok(if self.little {
            f64::from_le_bytes(b)
        } else {
            f64::from_be_bytes(b)
        })
    }

    /// A fixed array of `N` doubles.
    pub fn f64_array<const N: usize>(&mut self, what: &'static str) -> Result<[f64; N], CdrError> {
        let mut out = [0.0; N];
        for v in &mut out {
            *v = self.f64(what)?;
        }
        Ok(out)
    }

    /// A sequence's element count, checked against the bytes left (each element takes at least
    /// `min_element_bytes`), so a corrupt count cannot ask for gigabytes.
    fn count(&mut self, what: &'static str, min_element_bytes: usize) -> Result<usize, CdrError> {
        let n = self.u32(what)? as usize;
        let left = self.body.len() - self.pos;
        if n.saturating_mul(min_element_bytes) > left {
            return Err(CdrError::Truncated {
                what,
                offset: self.pos,
                need: n.saturating_mul(min_element_bytes),
                have: left,
            });
        }
        Ok(n)
    }

    /// A string: its length counts the closing NUL (an empty length is tolerated as "").
    pub fn string(&mut self, what: &'static str) -> Result<String, CdrError> {
        let n = self.count(what, 1)?;
        let offset = self.pos;
        let bytes = self.take(what, n, 1)?;
        let text = match bytes.split_last() {
            None => &[][..],
            Some((0, text)) => text,
            Some(_) => {
                return Err(CdrError::Invalid {
                    what,
                    offset,
                    detail: "string without its closing NUL".into(),
                });
            }
        };
        String::from_utf8(text.to_vec()).map_err(|e| CdrError::Invalid {
            what,
            offset,
            detail: format!("not UTF-8: {e}"),
        })
    }

    /// A byte sequence, borrowed.
    pub fn bytes(&mut self, what: &'static str) -> Result<&'a [u8], CdrError> {
        let n = self.count(what, 1)?;
        self.take(what, n, 1)
    }

    /// A sequence of doubles.
    pub fn f64_seq(&mut self, what: &'static str) -> Result<Vec<f64>, CdrError> {
        let n = self.count(what, 8)?;
        (0..n).map(|_| self.f64(what)).collect()
    }
}

/// Writes one little-endian CDR payload.
#[derive(Debug, Default)]
pub struct CdrWriter {
    body: Vec<u8>,
}

impl CdrWriter {
    pub fn new() -> Self {
        Self::default()
    }

    fn align(&mut self, n: usize) {
        let to = self.body.len().next_multiple_of(n);
        self.body.resize(to, 0);
    }

    pub fn u8(&mut self, v: u8) -> &mut Self {
        self.body.push(v);
        self
    }

    pub fn u32(&mut self, v: u32) -> &mut Self {
        self.align(4);
        self.body.extend_from_slice(&v.to_le_bytes());
        self
    }

    pub fn i32(&mut self, v: i32) -> &mut Self {
        self.u32(v as u32)
    }

    pub fn f64(&mut self, v: f64) -> &mut Self {
        self.align(8);
        self.body.extend_from_slice(&v.to_le_bytes());
        self
    }

    pub fn string(&mut self, s: &str) -> &mut Self {
        self.u32(s.len() as u32 + 1);
        self.body.extend_from_slice(s.as_bytes());
        self.body.push(0);
        self
    }

    pub fn bytes(&mut self, b: &[u8]) -> &mut Self {
        self.u32(b.len() as u32);
        self.body.extend_from_slice(b);
        self
    }

    /// The payload: the little-endian encapsulation header, then the body.
    pub fn finish(&self) -> Vec<u8> {
        let mut out = vec![0, 1, 0, 0];
        out.extend_from_slice(&self.body);
        out
    }
}

#[cfg(test)]
mod tests {
    // Decoded values are compared with what was written: exact equality is the point.
    #![allow(clippy::float_cmp)]

    use super::*;

    #[test]
    fn fields_are_aligned_from_the_end_of_the_header() {
        let mut w = CdrWriter::new();
        w.u8(7).f64(1.5).string("ab").u32(9);
        let payload = w.finish();
        // u8 at 0, pad to 8, f64 at 8..16, string length at 16, "ab\0" at 20..23, pad, u32 at 24.
        assert_eq!(payload.len(), 4 + 28);
        let mut r = CdrReader::new(&payload).unwrap();
        assert_eq!(r.u8("a").unwrap(), 7);
        assert_eq!(r.f64("b").unwrap(), 1.5);
        assert_eq!(r.string("c").unwrap(), "ab");
        assert_eq!(r.u32("d").unwrap(), 9);
        assert!(matches!(
            r.u8("e"),
            Err(CdrError::Truncated { what: "e", .. })
        ));
    }

    #[test]
    fn big_endian_payloads_read_too() {
        let payload = [0, 0, 0, 0, 0, 0, 1, 2];
        assert_eq!(CdrReader::new(&payload).unwrap().u32("x").unwrap(), 258);
    }

    #[test]
    fn bad_headers_counts_and_strings_are_named_errors() {
        assert_eq!(
            CdrReader::new(&[0, 1]).unwrap_err(),
            CdrError::NoHeader { len: 2 }
        );
        assert!(matches!(
            CdrReader::new(&[0, 7, 0, 0]).unwrap_err(),
            CdrError::Encapsulation { id: [0, 7] }
        ));
        // A count of 2^32 - 1 bytes with 4 left: truncated, not an allocation.
        let mut r = CdrReader::new(&[0, 1, 0, 0, 255, 255, 255, 255, 1, 2, 3, 4]).unwrap();
        assert!(matches!(
            r.bytes("data"),
            Err(CdrError::Truncated { what: "data", .. })
        ));
        // A string without its NUL.
        let mut r = CdrReader::new(&[0, 1, 0, 0, 2, 0, 0, 0, b'a', b'b']).unwrap();
        assert!(matches!(
            r.string("encoding"),
            Err(CdrError::Invalid {
                what: "encoding",
                ..
            })
        ));
    }
}
