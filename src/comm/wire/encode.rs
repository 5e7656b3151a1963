//! Encoding: the envelope, then each tensor in the chosen [`Coding`].

use super::envelope::{
    KIND_F32, MAGIC, MAX_DIMS, MAX_ELEMENTS, MAX_TENSORS, VERSION, WireError, put_f32s, put_varint,
    shape_numel,
};
use super::fixed::write_fixed;
use super::message::{Message, PayloadRef};
use super::range::write_entropy_or_fixed;
use super::runs::{RunEncoder, write_runs_or_fallback};
use serde::{Deserialize, Deserializer, Serialize};

/// How quantized payloads are packed (the `consensus.coding` setting).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Coding {
    /// Layered zero-run-length Golomb-Rice coding (kind 3, the default):
    /// within a few percent of the level entropy at a small fraction of the
    /// range coder's time. Fixed width when that is not larger; kind 2 for
    /// a tensor too sparse for kind 3's density bound.
    #[default]
    RunLength,
    /// Plain `ceil(log2(2n+1))` bits per level (for comparison).
    FixedWidth,
    /// Kind 2 for every quantized tensor, in the unit tests only: kind 2
    /// stays in the format as kind 3's fallback, and forcing it lets the
    /// tests reach its decoder with every message shape. Not a setting:
    /// it saved 6-8% over kind 3 at 7-26 times the time (docs/comm.md).
    #[cfg(test)]
    Entropy,
}

/// The settings' names of the codings, for error messages.
const CODINGS: &str = "`run_length` (the default) and `fixed_width`";

impl Coding {
    /// The coding named `name` in a configuration file, or what is wrong.
    fn from_name(name: &str) -> Result<Self, String> {
        match name {
            "run_length" => Ok(Coding::RunLength),
            "fixed_width" => Ok(Coding::FixedWidth),
            // Old configurations may name it; say why it is gone.
            "entropy" => Err(format!(
                "coding `entropy` (the range coder, wire kind 2) was removed: on \
                 trained QMACACC(1), (2), (4) messages it was 6-8% smaller than \
                 `run_length` at 7-26 times its encode+decode time (docs/comm.md); \
                 the codings are {CODINGS}"
            )),
            other => Err(format!(
                "unknown coding `{other}`: the codings are {CODINGS}"
            )),
        }
    }
}

impl<'de> Deserialize<'de> for Coding {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let name = String::deserialize(d)?;
        Coding::from_name(&name).map_err(serde::de::Error::custom)
    }
}

/// Encode `msg` into `out` (cleared first; its capacity is reused).
/// Returns the number of bytes written.
pub fn encode_into(msg: &Message, coding: Coding, out: &mut Vec<u8>) -> Result<usize, WireError> {
    encode_parts_into(
        msg.sender,
        msg.round,
        msg.tensors.len(),
        |ti| {
            let t = &msg.tensors[ti];
            (t.shape.as_slice(), t.payload.as_ref())
        },
        coding,
        out,
    )
}

/// Allocating wrapper of [`encode_into`].
pub fn encode(msg: &Message, coding: Coding) -> Result<Vec<u8>, WireError> {
    let mut out = Vec::new();
    encode_into(msg, coding, &mut out)?;
    Ok(out)
}

/// [`encode_into`] of the message from `sender` in round `round` whose
/// `count` tensors are `tensor(0..count)` (shape and payload, borrowed):
/// the same bytes as encoding the owned [`Message`], without building it.
pub fn encode_parts_into<'a>(
    sender: u32,
    round: u64,
    count: usize,
    tensor: impl FnMut(usize) -> (&'a [u32], PayloadRef<'a>),
    coding: Coding,
    out: &mut Vec<u8>,
) -> Result<usize, WireError> {
    out.clear();
    let res = encode_body(sender, round, count, tensor, coding, out);
    if res.is_err() {
        out.clear();
    }
    res.map(|()| out.len())
}

fn encode_body<'a>(
    sender: u32,
    round: u64,
    count: usize,
    mut tensor: impl FnMut(usize) -> (&'a [u32], PayloadRef<'a>),
    coding: Coding,
    out: &mut Vec<u8>,
) -> Result<(), WireError> {
    if count > MAX_TENSORS {
        return Err(WireError::LimitExceeded {
            what: "tensor count",
            value: count as u64,
            limit: MAX_TENSORS as u64,
        });
    }
    out.extend_from_slice(&MAGIC);
    out.push(VERSION);
    let mut runs = RunEncoder::default();
    put_varint(out, u64::from(sender));
    put_varint(out, round);
    put_varint(out, count as u64);
    let mut total: u64 = 0;
    for ti in 0..count {
        let (shape, payload) = tensor(ti);
        if shape.len() > MAX_DIMS {
            return Err(WireError::LimitExceeded {
                what: "tensor dimensions",
                value: shape.len() as u64,
                limit: MAX_DIMS as u64,
            });
        }
        let numel = shape_numel(shape);
        let len = payload.len();
        if numel != len as u64 {
            return Err(WireError::ShapeMismatch {
                tensor: ti,
                numel,
                len,
            });
        }
        total += numel;
        if total > MAX_ELEMENTS as u64 {
            return Err(WireError::LimitExceeded {
                what: "message elements",
                value: total,
                limit: MAX_ELEMENTS as u64,
            });
        }
        let record_start = out.len();
        put_varint(out, shape.len() as u64);
        for &d in shape {
            put_varint(out, u64::from(d));
        }
        match payload {
            PayloadRef::Full(v) => {
                out.push(KIND_F32);
                put_f32s(out, v);
            }
            PayloadRef::Quantized(q) => {
                let invalid = |source| WireError::InvalidTensor { tensor: ti, source };
                match coding {
                    Coding::FixedWidth => {
                        q.validate().map_err(invalid)?;
                        write_fixed(q, out);
                    }
                    #[cfg(test)]
                    Coding::Entropy => {
                        q.validate().map_err(invalid)?;
                        write_entropy_or_fixed(q, out);
                    }
                    Coding::RunLength => {
                        // The run-length encoder checks the levels itself,
                        // in its first pass; `validate` then names the
                        // offending level (the two checks agree, but the
                        // range coder would be correct either way).
                        q.validate_params().map_err(invalid)?;
                        if !write_runs_or_fallback(q, record_start, &mut runs, out) {
                            q.validate().map_err(invalid)?;
                            write_entropy_or_fixed(q, out);
                        }
                    }
                }
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod coding_names {
    use super::Coding;
    use serde::{Deserialize, Serialize};

    #[derive(Debug, PartialEq, Serialize, Deserialize)]
    struct Settings {
        coding: Coding,
    }

    fn parse(name: &str) -> Result<Coding, String> {
        toml::from_str::<Settings>(&format!("coding = \"{name}\""))
            .map(|s| s.coding)
            .map_err(|e| e.to_string())
    }

    #[test]
    fn settings_name_the_two_codings_and_round_trip() {
        assert_eq!(parse("run_length"), Ok(Coding::RunLength));
        assert_eq!(parse("fixed_width"), Ok(Coding::FixedWidth));
        for coding in [Coding::RunLength, Coding::FixedWidth] {
            let text = toml::to_string(&Settings { coding }).unwrap();
            assert_eq!(toml::from_str::<Settings>(&text).unwrap().coding, coding);
        }
        assert_eq!(
            toml::to_string(&Settings {
                coding: Coding::default()
            })
            .unwrap()
            .trim(),
            "coding = \"run_length\""
        );
    }

    #[test]
    fn the_removed_range_coder_and_unknown_names_say_what_exists() {
        let e = parse("entropy").unwrap_err();
        assert!(e.contains("`entropy`") && e.contains("was removed"), "{e}");
        assert!(
            e.contains("`run_length` (the default) and `fixed_width`"),
            "{e}"
        );
        let e = parse("runlength").unwrap_err();
        assert!(e.contains("unknown coding `runlength`"), "{e}");
        assert!(
            e.contains("`run_length` (the default) and `fixed_width`"),
            "{e}"
        );
        assert!(toml::from_str::<Settings>("coding = 3").is_err());
    }
}
