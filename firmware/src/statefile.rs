//! Files of state vectors: what the host writes from real missions and the harness
//! (`src/bin/harness.rs`) runs the network on, defined once for both.
//!
//! * **Text** (any name not ending in `.f32`): one state per line, decimal numbers separated
//!   by spaces, tabs or commas; blank lines and lines starting with `#` are skipped. The
//!   writer prints every value with Rust's shortest round-trip formatting, and the reader
//!   parses decimal text to the nearest `f32` (`core`'s parser, correctly rounded), so a
//!   state survives the round trip bit for bit on every target.
//! * **Binary** (a name ending in `.f32`): little-endian `f32`, `inputs` values per state,
//!   back to back, no header.
//!
//! `no_std` and allocation-free: the readers are iterators yielding fixed-size [`State`]s.

use core::fmt;

use crate::config::MAX_INPUTS;

/// `true` if a file of this name holds binary states (it ends in `.f32`).
pub fn is_binary_name(name: &str) -> bool {
    name.ends_with(".f32")
}

/// Why a states file could not be read or written.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StateFileError {
    /// A binary file whose length is not a whole number of states.
    BinaryLength {
        /// Bytes in the file.
        bytes: usize,
        /// Bytes of one state (`4 * inputs`).
        row: usize,
    },
    /// A token of a text line is not a number.
    BadNumber {
        /// Line number, from 1.
        line: usize,
    },
    /// A text line does not hold `inputs` numbers.
    WrongCount {
        /// Line number, from 1.
        line: usize,
        /// Numbers on the line (counting stops past [`MAX_INPUTS`]).
        got: usize,
        /// Numbers expected.
        expected: usize,
    },
    /// `inputs` is zero or above [`MAX_INPUTS`].
    BadInputs,
    /// The output buffer is too small.
    BufferTooSmall,
}

impl fmt::Display for StateFileError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            StateFileError::BinaryLength { bytes, row } => {
                write!(f, "{bytes} bytes is not a multiple of {row}")
            }
            StateFileError::BadNumber { line } => write!(f, "line {line}: not a number"),
            StateFileError::WrongCount {
                line,
                got,
                expected,
            } => write!(
                f,
                "line {line}: {got} values, the network has {expected} inputs"
            ),
            StateFileError::BadInputs => write!(f, "inputs must be in 1..={MAX_INPUTS}"),
            StateFileError::BufferTooSmall => f.write_str("output buffer too small"),
        }
    }
}

impl core::error::Error for StateFileError {}

/// One state vector of at most [`MAX_INPUTS`] values.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct State {
    values: [f32; MAX_INPUTS],
    len: usize,
}

impl AsRef<[f32]> for State {
    fn as_ref(&self) -> &[f32] {
        self.as_slice()
    }
}

impl State {
    /// The values.
    pub fn as_slice(&self) -> &[f32] {
        self.values.get(..self.len).unwrap_or(&[])
    }
}

fn check_inputs(inputs: usize) -> Result<usize, StateFileError> {
    if inputs == 0 || inputs > MAX_INPUTS {
        Err(StateFileError::BadInputs)
    } else {
        Ok(inputs)
    }
}

/// The states of a text file, in order (see the module docs).
#[derive(Clone, Debug)]
pub struct TextStates<'a> {
    lines: core::str::Lines<'a>,
    line: usize,
    inputs: usize,
    failed: bool,
}

impl<'a> TextStates<'a> {
    /// Reads states of `inputs` values from `text`.
    pub fn new(text: &'a str, inputs: usize) -> Result<Self, StateFileError> {
        Ok(TextStates {
            lines: text.lines(),
            line: 0,
            inputs: check_inputs(inputs)?,
            failed: false,
        })
    }

    fn parse(&self, line: &str) -> Result<State, StateFileError> {
        let mut s = State {
            values: [0.0; MAX_INPUTS],
            len: 0,
        };
        let mut got = 0usize;
        for token in line
            .split(|c: char| c == ',' || c.is_whitespace())
            .filter(|t| !t.is_empty())
        {
            let x: f32 = token
                .parse()
                .map_err(|_| StateFileError::BadNumber { line: self.line })?;
            if let Some(v) = s.values.get_mut(got) {
                *v = x;
            }
            got = got.saturating_add(1);
        }
        if got != self.inputs {
            return Err(StateFileError::WrongCount {
                line: self.line,
                got,
                expected: self.inputs,
            });
        }
        s.len = got;
        Ok(s)
    }
}

impl Iterator for TextStates<'_> {
    type Item = Result<State, StateFileError>;

    /// The next state, or the error of the line that failed (after which it ends).
    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        for line in self.lines.by_ref() {
            self.line = self.line.saturating_add(1);
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let r = self.parse(line);
            self.failed = r.is_err();
            return Some(r);
        }
        None
    }
}

/// The states of a binary (`.f32`) file, in order.
#[derive(Clone, Debug)]
pub struct BinaryStates<'a> {
    rows: core::slice::ChunksExact<'a, u8>,
    inputs: usize,
}

impl<'a> BinaryStates<'a> {
    /// Reads states of `inputs` values from `bytes`, whose length must be a multiple of
    /// `4 * inputs`.
    pub fn new(bytes: &'a [u8], inputs: usize) -> Result<Self, StateFileError> {
        let inputs = check_inputs(inputs)?;
        let row = inputs * 4;
        if bytes.len() % row != 0 {
            return Err(StateFileError::BinaryLength {
                bytes: bytes.len(),
                row,
            });
        }
        Ok(BinaryStates {
            rows: bytes.chunks_exact(row),
            inputs,
        })
    }
}

impl Iterator for BinaryStates<'_> {
    type Item = State;

    fn next(&mut self) -> Option<State> {
        let row = self.rows.next()?;
        let mut s = State {
            values: [0.0; MAX_INPUTS],
            len: self.inputs,
        };
        for (v, b) in s.values.iter_mut().zip(row.chunks_exact(4)) {
            *v = <[u8; 4]>::try_from(b).map_or(0.0, f32::from_le_bytes);
        }
        Some(s)
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        self.rows.size_hint()
    }
}

/// Writes `state` as one text line (values separated by one space, then `\n`), in the
/// shortest decimal form that reads back to the same `f32`.
pub fn write_text_state<W: fmt::Write>(out: &mut W, state: &[f32]) -> fmt::Result {
    for (i, x) in state.iter().enumerate() {
        if i > 0 {
            out.write_char(' ')?;
        }
        write!(out, "{x:?}")?;
    }
    out.write_char('\n')
}

/// Writes `state` as little-endian `f32`s into `out` (`4 * state.len()` bytes); returns the
/// bytes written.
pub fn write_binary_state(state: &[f32], out: &mut [u8]) -> Result<usize, StateFileError> {
    let n = state.len().saturating_mul(4);
    let dst = out.get_mut(..n).ok_or(StateFileError::BufferTooSmall)?;
    for (d, x) in dst.chunks_exact_mut(4).zip(state) {
        d.copy_from_slice(&x.to_le_bytes());
    }
    Ok(n)
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use std::string::String;
    use std::vec::Vec;

    #[test]
    fn text_round_trips_bit_for_bit() {
        let a = [0.1f32, 1.0 / 3.0, 0.0, 1.0, 1e-7, 0.99999994];
        let b = [0.5f32, 0.25, 0.125, 0.0625, f32::MIN_POSITIVE, 7.0];
        let mut text = String::from("# two states\n\n");
        write_text_state(&mut text, &a).unwrap();
        write_text_state(&mut text, &b).unwrap();
        let got: Vec<State> = TextStates::new(&text, 6)
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(got.len(), 2);
        for (s, want) in got.iter().zip([&a, &b]) {
            let bits: Vec<u32> = s.as_slice().iter().map(|x| x.to_bits()).collect();
            let want: Vec<u32> = want.iter().map(|x| x.to_bits()).collect();
            assert_eq!(bits, want);
        }
    }

    #[test]
    fn text_separators_and_errors() {
        let s: Vec<_> = TextStates::new("1, 2\t3\n  # c\n4,5,6", 3)
            .unwrap()
            .collect();
        assert_eq!(s.len(), 2);
        assert_eq!(s[1].unwrap().as_slice(), &[4.0, 5.0, 6.0]);
        let mut it = TextStates::new("1 2 3\n1 x 3\n1 2 3", 3).unwrap();
        assert!(it.next().unwrap().is_ok());
        assert_eq!(it.next(), Some(Err(StateFileError::BadNumber { line: 2 })));
        assert_eq!(it.next(), None);
        let mut it = TextStates::new("\n1 2", 3).unwrap();
        assert_eq!(
            it.next(),
            Some(Err(StateFileError::WrongCount {
                line: 2,
                got: 2,
                expected: 3
            }))
        );
        let long: String = (0..200).map(|_| "1 ").collect();
        let mut it = TextStates::new(&long, 3).unwrap();
        assert!(matches!(
            it.next(),
            Some(Err(StateFileError::WrongCount { got: 200, .. }))
        ));
        assert_eq!(
            TextStates::new("", 0).err(),
            Some(StateFileError::BadInputs)
        );
        assert_eq!(
            TextStates::new("", MAX_INPUTS + 1).err(),
            Some(StateFileError::BadInputs)
        );
    }

    #[test]
    fn binary_round_trips() {
        let a = [0.1f32, -2.5, 3.0];
        let mut buf = [0u8; 24];
        assert_eq!(write_binary_state(&a, &mut buf), Ok(12));
        assert_eq!(write_binary_state(&a, &mut buf[12..]), Ok(12));
        assert_eq!(
            write_binary_state(&a, &mut buf[..8]),
            Err(StateFileError::BufferTooSmall)
        );
        let got: Vec<State> = BinaryStates::new(&buf, 3).unwrap().collect();
        assert_eq!(got.len(), 2);
        assert_eq!(got[1].as_slice(), &a);
        assert_eq!(
            BinaryStates::new(&buf[..10], 3).err(),
            Some(StateFileError::BinaryLength { bytes: 10, row: 12 })
        );
        assert!(is_binary_name("s.f32") && !is_binary_name("s.txt"));
    }
}
