//! The state vector the auctioneer sees (IV-B): built from one auction's [`Book`] alone, so
//! the trainer and the firmware call this same function on the same data.
//!
//! The USVs are interchangeable, so the fleet is pooled (statistics and a histogram of
//! batteries) rather than listed: the vector has the same meaning for any fleet size, and no
//! permutation of the USVs changes it. Every entry lies in `[0, 1]` (docs/model.md).
//!
//! | index | feature |
//! |---|---|
//! | 0..7 | H, D, E, S, R, Np, Nm |
//! | 7 | P / 2 (eq. 10) |
//! | 8, 9 | E - S, S - R (room left by the dependency chain) |
//! | 10 | iteration / max_iterations |
//! | 11..15 | battery fraction: min, mean, max, standard deviation |
//! | 15..24 | share of the fleet per battery decile 0-10 %, ..., 70-80 %, 80-100 % |
//! | 24 | share of the fleet on a specific path |
//! | 25, 26 | mean CPU, memory use |
//! | 27 | capacity bids / (fleet x MAX_BIDS_PER_USV) |
//! | 28..33 | tasks offered at this auction per type / fleet |
//! | 33..38 | tasks running per type / fleet |
//! | 38..43 | mean battery of the servers offering each type (0 when none) |

use crate::area::clamp01;
use crate::auction::{Book, MAX_BIDS_PER_USV};

/// Length of the state vector.
pub const STATE_LEN: usize = 43;

/// The output slice has the wrong length.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WrongLength {
    /// The length given.
    pub got: usize,
}

impl core::fmt::Display for WrongLength {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "a state of {} values, expected {STATE_LEN}", self.got)
    }
}

impl core::error::Error for WrongLength {}

/// Encode `book` into `out` (length [`STATE_LEN`]). Any book gives finite values in `[0, 1]`.
pub fn encode(book: &Book, out: &mut [f32]) -> Result<(), WrongLength> {
    if out.len() != STATE_LEN {
        return Err(WrongLength { got: out.len() });
    }
    let mut v = [0.0f64; STATE_LEN];
    let a = &book.area;
    v[0] = a.hazard;
    v[1] = a.density;
    v[2] = a.exploration;
    v[3] = a.search;
    v[4] = a.rescue;
    v[5] = a.path_need;
    v[6] = a.merge_need;
    v[7] = a.penalty() / 2.0;
    v[8] = a.exploration - a.search;
    v[9] = a.search - a.rescue;
    v[10] = if book.max_iterations == 0 {
        0.0
    } else {
        book.iteration as f64 / book.max_iterations as f64
    };

    let n = book.usvs.len();
    if n > 0 {
        let nf = n as f64;
        let (mut lo, mut hi, mut sum, mut sq) = (f64::INFINITY, f64::NEG_INFINITY, 0.0, 0.0);
        let (mut path, mut cpu, mut mem) = (0.0, 0.0, 0.0);
        let mut hist = [0.0f64; 9];
        for u in &book.usvs {
            let b = clamp01(u.battery);
            lo = lo.min(b);
            hi = hi.max(b);
            sum += b;
            sq += b * b;
            let bin = ((b * 10.0) as usize).min(8);
            if let Some(h) = hist.get_mut(bin) {
                *h += 1.0 / nf;
            }
            path += u.on_path as u8 as f64 / nf;
            cpu += clamp01(u.cpu_used) / nf;
            mem += clamp01(u.mem_used) / nf;
        }
        let mean = sum / nf;
        v[11] = lo;
        v[12] = mean;
        v[13] = hi;
        v[14] = libm::sqrt((sq / nf - mean * mean).max(0.0));
        v[15..24].copy_from_slice(&hist);
        v[24] = path;
        v[25] = cpu;
        v[26] = mem;
        v[27] = book.bids.len() as f64 / (nf * MAX_BIDS_PER_USV as f64);
        let mut battery_sum = [0.0f64; 5];
        let mut offered = [0.0f64; 5];
        for t in &book.tasks {
            *t.kind.entry_mut(&mut offered) += 1.0;
            *t.kind.entry_mut(&mut battery_sum) += book
                .usvs
                .get(t.server as usize)
                .map_or(0.0, |u| clamp01(u.battery));
        }
        for (x, &o) in v[28..33].iter_mut().zip(offered.iter()) {
            *x = o / nf;
        }
        for (x, &r) in v[33..38].iter_mut().zip(book.running.iter()) {
            *x = r as f64 / nf;
        }
        for (x, (&b, &o)) in v[38..43]
            .iter_mut()
            .zip(battery_sum.iter().zip(offered.iter()))
        {
            *x = if o > 0.0 { b / o } else { 0.0 };
        }
    }
    for (o, x) in out.iter_mut().zip(v.iter()) {
        *o = clamp01(*x) as f32;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::area::Area;
    use crate::auction::{Book, TaskRequest, UsvStatus};
    use crate::settings::Needs;
    use crate::task::TaskType;

    #[test]
    fn features_by_hand() {
        let mut area = Area::new(0.2, 0.1);
        area.exploration = 0.5;
        area.search = 0.3;
        area.rescue = 0.1;
        area.path_need = 0.5;
        let mut book = Book::new(area, 100, 1000, 3);
        for (b, path) in [(0.95, false), (0.55, true), (0.05, false), (0.45, false)] {
            book.usvs
                .push(UsvStatus {
                    battery: b,
                    cpu_used: 0.5,
                    mem_used: 0.25,
                    on_path: path,
                })
                .unwrap();
        }
        let needs = Needs { cpu: 0.3, mem: 0.3 };
        book.tasks
            .push(TaskRequest {
                kind: TaskType::Search,
                server: 0,
                needs,
            })
            .unwrap();
        book.tasks
            .push(TaskRequest {
                kind: TaskType::Search,
                server: 2,
                needs,
            })
            .unwrap();
        book.running[TaskType::Merging as usize] = 2;
        let mut out = [0.0f32; STATE_LEN];
        encode(&book, &mut out).unwrap();
        let close = |i: usize, want: f64| {
            assert!(
                (out[i] as f64 - want).abs() < 1e-6,
                "feature {i}: {} != {want}",
                out[i]
            )
        };
        close(0, 0.2);
        close(7, (0.75 + 1.0) / 2.0);
        close(8, 0.2);
        close(9, 0.2);
        close(10, 0.1);
        close(11, 0.05);
        close(12, 0.5);
        close(13, 0.95);
        // std of {0.95, 0.55, 0.05, 0.45}: deviations .45 .05 -.45 -.05 -> var = 0.1025
        close(14, 0.1025f64.sqrt());
        close(15, 0.25); // 0.05 in decile 0
        close(19, 0.25); // 0.45 in decile 4
        close(20, 0.25); // 0.55 in decile 5
        close(23, 0.25); // 0.95 in the top bin
        close(24, 0.25);
        close(25, 0.5);
        close(26, 0.25);
        close(29, 0.5); // two search tasks over four USVs
        close(37, 0.5); // two merging tasks running
        close(39, 0.5); // servers' batteries 0.95 and 0.05
        assert_eq!(encode(&book, &mut [0.0; 3]), Err(WrongLength { got: 3 }));
    }

    /// Issue 23: the state is independent of the fleet's size. A fleet of 10 USVs and the
    /// same fleet twice over (20 USVs, every task, bid and running count doubled) give the
    /// same 43 features: every fleet feature is a mean, a share or an extreme.
    #[test]
    fn doubling_the_fleet_leaves_the_state_unchanged() {
        use crate::auction::capacity_bids;
        use crate::settings::FleetIndex;
        let mut area = Area::new(0.3, 0.2);
        area.exploration = 0.6;
        let needs = Needs { cpu: 0.3, mem: 0.3 };
        let build = |copies: usize| {
            let mut book = Book::new(area, 40, 1000, 3);
            for c in 0..copies {
                for i in 0..10 {
                    let u = UsvStatus {
                        battery: 0.1 + 0.085 * i as f64,
                        cpu_used: 0.05 * (i % 4) as f64,
                        mem_used: 0.1,
                        on_path: i % 3 == 0,
                    };
                    book.usvs.push(u).unwrap();
                    let me = (c * 10 + i) as FleetIndex;
                    for b in capacity_bids(me, &u, needs, needs) {
                        book.bids.push(b).unwrap();
                    }
                    if i % 2 == 0 {
                        let kind = TaskType::ALL[i / 2];
                        book.tasks
                            .push(TaskRequest {
                                kind,
                                server: me,
                                needs,
                            })
                            .unwrap();
                    }
                }
            }
            let k = copies as FleetIndex;
            book.running = [k, 0, 2 * k, 0, k];
            book.validate().unwrap();
            let mut out = [0.0f32; STATE_LEN];
            encode(&book, &mut out).unwrap();
            out
        };
        let (one, two) = (build(1), build(2));
        for (i, (a, b)) in one.iter().zip(two.iter()).enumerate() {
            assert!((a - b).abs() < 1e-6, "feature {i}: {a} != {b}");
        }
        assert!(one[29] > 0.0 && one[27] > 0.0 && one[24] > 0.0);
    }
}
