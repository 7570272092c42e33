//! Standard output through semihosting, a line at a time (one host call per line, not one
//! per formatted fragment).

/// A line buffer in front of semihosting's stdout.
pub struct Out {
    buf: [u8; 2048],
    len: usize,
}

impl Out {
    /// An empty buffer.
    pub const fn new() -> Self {
        Out {
            buf: [0; 2048],
            len: 0,
        }
    }

    /// Writes the buffered bytes out.
    pub fn flush(&mut self) {
        if let (Some(bytes), Ok(mut stdout)) = (self.buf.get(..self.len), semihosting::io::stdout())
        {
            use semihosting::io::Write as _;
            // Nothing better to do with a failed write of the output than to go on: the
            // test then sees the missing line.
            let _ = stdout.write_all(bytes);
        }
        self.len = 0;
    }
}

impl core::fmt::Write for Out {
    fn write_str(&mut self, s: &str) -> core::fmt::Result {
        for &b in s.as_bytes() {
            if self.len >= self.buf.len() {
                self.flush();
            }
            if let Some(slot) = self.buf.get_mut(self.len) {
                *slot = b;
                self.len += 1;
            }
            if b == b'\n' {
                self.flush();
            }
        }
        Ok(())
    }
}
