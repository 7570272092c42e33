//! The `--faults` specification of `robocluster evaluate`: a comma-separated list of keys,
//! parsed into the simulator's [`Faults`] with an error that names the key and its allowed
//! range.
//!
//! | key | meaning | allowed |
//! |---|---|---|
//! | `auctioneer` | the auctioneer's USV fails at an iteration drawn uniformly in `1..=window` | — |
//! | `auctioneer=N` | ... at the end of iteration `N` | `1..=1000000` |
//! | `window=N` | the latest iteration of a random failure (default 100) | `1..=1000000`, with `auctioneer` |
//! | `every=K` | the auctioneer sends its weight file to the backup every `K` auctions (default 5) | `1..=1000000`, with `auctioneer` |
//! | `corrupt=P` | each transfer to the backup is corrupted (one bit flipped) with probability `P` | `[0, 1]`, with `auctioneer` |
//! | `comms=P` | each bid and each offer is lost with probability `P` | `[0, 1]` |
//! | `none` | no fault (alone) | — |
//!
//! Example: `--faults auctioneer,comms=0.1`.

use robocluster_shared::faults::{
    FailureTime, Faults, DEFAULT_FAILURE_WINDOW, DEFAULT_REPLICATE_EVERY,
};

/// A `--faults` specification that cannot be parsed; the message names the key and what it
/// allows.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct FaultSpecError(String);

impl From<String> for FaultSpecError {
    fn from(message: String) -> Self {
        FaultSpecError(message)
    }
}

impl From<&str> for FaultSpecError {
    fn from(message: &str) -> Self {
        FaultSpecError(message.to_string())
    }
}

/// The keys `--faults` accepts, as printed in errors.
pub const ALLOWED: &str =
    "auctioneer[=ITERATION], window=N, every=K, corrupt=P, comms=P, or none alone";

fn probability(key: &str, v: &str) -> Result<f64, FaultSpecError> {
    match v.parse::<f64>() {
        Ok(p) if (0.0..=1.0).contains(&p) => Ok(p),
        Ok(p) => Err(FaultSpecError(format!(
            "fault `{key}` must be a probability in [0, 1], got {p}"
        ))),
        Err(_) => Err(FaultSpecError(format!(
            "fault `{key}` must be a probability in [0, 1], got `{v}`"
        ))),
    }
}

fn count(key: &str, v: &str, what: &str) -> Result<u32, FaultSpecError> {
    match v.parse::<u64>() {
        Ok(n) if (1..=1_000_000).contains(&n) => Ok(n as u32),
        _ => Err(FaultSpecError(format!(
            "fault `{key}` must be a number of {what} in 1..=1000000, got `{v}`"
        ))),
    }
}

/// The backup's keys (`window`, `every`, `corrupt`, each given or not) need `auctioneer`.
fn backup_keys_need_a_failure(
    window: bool,
    every: bool,
    corrupt: bool,
) -> Result<(), FaultSpecError> {
    for (key, given) in [("window", window), ("every", every), ("corrupt", corrupt)] {
        if given {
            return Err(FaultSpecError(format!(
                "fault `{key}` concerns the backup auctioneer: add `auctioneer`"
            )));
        }
    }
    Ok(())
}

/// Parse a `--faults` specification.
pub fn parse(spec: &str) -> Result<Faults, FaultSpecError> {
    let spec = spec.trim();
    if spec.is_empty() {
        return Err(FaultSpecError(format!(
            "empty fault specification (allowed: {ALLOWED})"
        )));
    }
    let mut f = Faults::NONE;
    let mut seen: Vec<&str> = Vec::new();
    let (mut window, mut every, mut corrupt) = (None, None, None);
    let mut at = None;
    let mut failure = false;
    for item in spec.split(',') {
        let item = item.trim();
        let (key, value) = match item.split_once('=') {
            Some((k, v)) => (k.trim(), Some(v.trim())),
            None => (item, None),
        };
        if key.is_empty() {
            return Err(FaultSpecError(format!(
                "empty fault in `{spec}` (allowed: {ALLOWED})"
            )));
        }
        if seen.contains(&key) {
            return Err(FaultSpecError(format!("fault `{key}` is given twice")));
        }
        seen.push(key);
        let need = |form: &str| -> Result<&str, FaultSpecError> {
            value.ok_or_else(|| format!("fault `{key}` needs a value: {form}").into())
        };
        match key {
            "none" => {
                if value.is_some() || spec.contains(',') {
                    return Err("fault `none` takes no value and stands alone".into());
                }
                return Ok(Faults::NONE);
            }
            "auctioneer" => {
                failure = true;
                if let Some(v) = value {
                    at = Some(count(key, v, "iterations")?);
                }
            }
            "window" => window = Some(count(key, need("window=N")?, "iterations")?),
            "every" => every = Some(count(key, need("every=K")?, "auctions")?),
            "corrupt" => corrupt = Some(probability(key, need("corrupt=P")?)?),
            "comms" => f.message_loss = probability(key, need("comms=P")?)?,
            _ => {
                return Err(FaultSpecError(format!(
                    "unknown fault `{key}` (allowed: {ALLOWED})"
                )));
            }
        }
    }
    if !failure {
        backup_keys_need_a_failure(window.is_some(), every.is_some(), corrupt.is_some())?;
    }
    if at.is_some() && window.is_some() {
        return Err("fault `window` is for a random failure: not with `auctioneer=N`".into());
    }
    if failure {
        f.auctioneer = Some(match at {
            Some(i) => FailureTime::At(i),
            None => FailureTime::Uniform {
                last: window.unwrap_or(DEFAULT_FAILURE_WINDOW),
            },
        });
        f.replicate_every = every.unwrap_or(DEFAULT_REPLICATE_EVERY);
        f.transfer_corruption = corrupt.unwrap_or(0.0);
    }
    Ok(f)
}

/// The canonical text of `f` (every key, defaults spelled out): `parse(&describe(f)) == f`.
pub fn describe(f: &Faults) -> String {
    let mut parts = Vec::new();
    match f.auctioneer {
        Some(FailureTime::Uniform { last }) => {
            parts.push("auctioneer".to_string());
            parts.push(format!("window={last}"));
        }
        Some(FailureTime::At(i)) => parts.push(format!("auctioneer={i}")),
        None => {}
    }
    if f.auctioneer.is_some() {
        parts.push(format!("every={}", f.replicate_every));
        parts.push(format!("corrupt={}", f.transfer_corruption));
    }
    if f.message_loss > 0.0 {
        parts.push(format!("comms={}", f.message_loss));
    }
    if parts.is_empty() {
        "none".into()
    } else {
        parts.join(",")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn good_specs() {
        let f = parse("auctioneer,comms=0.1").unwrap();
        assert_eq!(
            f,
            Faults {
                auctioneer: Some(FailureTime::Uniform {
                    last: DEFAULT_FAILURE_WINDOW
                }),
                message_loss: 0.1,
                ..Faults::NONE
            }
        );
        let g = parse(" auctioneer=37 , every=2, corrupt=0.5 ").unwrap();
        assert_eq!(g.auctioneer, Some(FailureTime::At(37)));
        assert_eq!((g.replicate_every, g.transfer_corruption), (2, 0.5));
        assert_eq!(parse("none").unwrap(), Faults::NONE);
        assert_eq!(parse("comms=0").unwrap(), Faults::NONE);
        for f in [f, g, parse("comms=0.2").unwrap(), Faults::NONE] {
            assert_eq!(parse(&describe(&f)).unwrap(), f, "{}", describe(&f));
        }
    }

    #[test]
    fn bad_specs_name_the_key_and_the_range() {
        let e = |s: &str| parse(s).unwrap_err().to_string();
        assert_eq!(
            e("comms=1.5"),
            "fault `comms` must be a probability in [0, 1], got 1.5"
        );
        assert!(e("comms=abc").contains("`comms`"));
        assert!(e("comms").contains("needs a value: comms=P"));
        assert!(e("corrupt=-0.1").contains("`corrupt` must be a probability in [0, 1]"));
        assert!(e("auctioneer,window=0")
            .contains("`window` must be a number of iterations in 1..=1000000"));
        assert!(e("auctioneer,every=x").contains("`every`"));
        assert!(e("auctioneer=0").contains("`auctioneer`"));
        assert!(e("typo=1").starts_with("unknown fault `typo` (allowed: auctioneer"));
        assert!(e("comms=0.1,comms=0.2").contains("given twice"));
        assert!(e("every=3").contains("add `auctioneer`"));
        assert!(e("auctioneer=5,window=9").contains("`window`"));
        assert!(e("none,comms=0.1").contains("`none`"));
        assert!(e("").contains("empty"));
        assert!(e("auctioneer,,comms=0.1").contains("empty fault"));
    }
}
