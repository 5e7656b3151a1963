//! A small TraCI client (SUMO's remote-control protocol) over TCP.
//!
//! Wire format (SUMO documentation, "TraCI/Protocol"): all integers are
//! big-endian. A message is a `u32` total length (itself included) followed
//! by commands; a command is a length byte covering the whole command (or a
//! zero byte and a `u32` length for commands longer than 255 bytes), the
//! command id and its payload. Every command is answered by a status
//! response (`id`, result byte 0x00 OK / 0x01 not implemented / 0xFF error,
//! a description string), possibly followed by a response command (a get
//! result, a subscription result). Strings are a `u32` length plus bytes.
//!
//! Only what the traffic-signal environment needs is implemented: the
//! version check, batched traffic-light set commands sent in one message
//! with the simulation step, `getControlledLanes` / id lists, variable
//! subscriptions (read from the step response), close. The decoder works on
//! byte slices and returns [`TraciError`] on any malformed input; it never
//! panics.

use std::collections::HashMap;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::Duration;
use thiserror::Error;

/// The TraCI API version SUMO 1.15 speaks (`TRACI_VERSION` in its
/// TraCIConstants.h); SUMO 1.9 to 1.15 answer 20 as well.
pub const API_VERSION: i32 = 20;

/// Command ids (SUMO's TraCIConstants.h).
pub mod cmd {
    pub const GET_VERSION: u8 = 0x00;
    pub const SIM_STEP: u8 = 0x02;
    pub const CLOSE: u8 = 0x7f;
    pub const GET_TL: u8 = 0xa2;
    pub const SUBSCRIBE_TL: u8 = 0xd2;
    pub const SET_TL: u8 = 0xc2;
    pub const GET_LANE: u8 = 0xa3;
    pub const SUBSCRIBE_LANE: u8 = 0xd3;
    pub const GET_LANEAREA: u8 = 0xad;
    pub const SUBSCRIBE_LANEAREA: u8 = 0xdd;
    pub const SUBSCRIBE_SIM: u8 = 0xdb;
    /// A get answer / subscription answer has the request id + 0x10.
    pub const RESPONSE_OFFSET: u8 = 0x10;
}

/// Variable ids.
pub mod var {
    pub const ID_LIST: u8 = 0x00;
    pub const LAST_STEP_VEHICLE_NUMBER: u8 = 0x10;
    pub const LAST_STEP_HALTING_NUMBER: u8 = 0x14;
    pub const WAITING_TIME: u8 = 0x7a;
    pub const TL_STATE: u8 = 0x20;
    pub const TL_PHASE_DURATION: u8 = 0x24;
    /// Set: jump to a phase of the running program (an int index).
    pub const TL_PHASE_INDEX: u8 = 0x22;
    /// Get / subscribe: the running program's phase index.
    pub const TL_CURRENT_PHASE: u8 = 0x28;
    pub const TL_CONTROLLED_LANES: u8 = 0x26;
    pub const ARRIVED_NUMBER: u8 = 0x79;
    pub const DEPARTED_NUMBER: u8 = 0x73;
}

/// Value type tags.
pub mod ty {
    pub const UBYTE: u8 = 0x07;
    pub const BYTE: u8 = 0x08;
    pub const INT: u8 = 0x09;
    pub const DOUBLE: u8 = 0x0b;
    pub const STRING: u8 = 0x0c;
    pub const STRINGLIST: u8 = 0x0e;
}

/// Largest message we accept from SUMO (a guard against a garbage length).
const MAX_MESSAGE: usize = 64 << 20;

/// What went wrong on the TraCI link.
#[derive(Debug, Error)]
pub enum TraciError {
    #[error("TraCI I/O error: {0}")]
    Io(#[from] std::io::Error),
    #[error("TraCI: SUMO did not answer within {0:?}")]
    Timeout(Duration),
    #[error("TraCI: SUMO closed the connection")]
    Closed,
    #[error("TraCI protocol violation: truncated data (needed {needed} more bytes at offset {at})")]
    Truncated { at: usize, needed: usize },
    #[error("TraCI protocol violation: {0}")]
    Malformed(String),
    #[error("TraCI: SUMO answered command 0x{cmd:02x} with {kind}: {message}")]
    Status {
        cmd: u8,
        kind: &'static str,
        message: String,
    },
    #[error(
        "TraCI: SUMO speaks API version {got} ({version}); this client needs {API_VERSION} (SUMO 1.15)"
    )]
    Version { got: i32, version: String },
}

/// A bounds-checked reader over received bytes.
#[derive(Debug, Clone)]
pub struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    pub fn new(buf: &'a [u8]) -> Self {
        Self { buf, pos: 0 }
    }
    /// Bytes not read yet.
    pub fn remaining(&self) -> usize {
        self.buf.len() - self.pos
    }
    pub fn pos(&self) -> usize {
        self.pos
    }
    fn take(&mut self, n: usize) -> Result<&'a [u8], TraciError> {
        if self.remaining() < n {
            return Err(TraciError::Truncated {
                at: self.pos,
                needed: n - self.remaining(),
            });
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    pub fn u8(&mut self) -> Result<u8, TraciError> {
        Ok(self.take(1)?[0])
    }
    pub fn i32(&mut self) -> Result<i32, TraciError> {
        let b = self.take(4)?;
        Ok(i32::from_be_bytes([b[0], b[1], b[2], b[3]]))
    }
    pub fn f64(&mut self) -> Result<f64, TraciError> {
        let b = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(f64::from_be_bytes(a))
    }
    fn len(&mut self) -> Result<usize, TraciError> {
        let n = self.i32()?;
        usize::try_from(n).map_err(|_| TraciError::Malformed(format!("negative length {n}")))
    }
    /// A string (u32 length + bytes); SUMO sends Latin-1 / ASCII ids.
    pub fn str(&mut self) -> Result<&'a str, TraciError> {
        let n = self.len()?;
        let b = self.take(n)?;
        std::str::from_utf8(b).map_err(|_| TraciError::Malformed("a string is not UTF-8".into()))
    }
    pub fn string_list(&mut self) -> Result<Vec<String>, TraciError> {
        let n = self.len()?;
        // Each string needs at least 4 bytes: reject absurd counts early.
        if n > self.remaining() / 4 {
            return Err(TraciError::Truncated {
                at: self.pos,
                needed: n * 4 - self.remaining(),
            });
        }
        (0..n).map(|_| self.str().map(str::to_owned)).collect()
    }
    /// A command header: returns (command id, the command's body reader);
    /// advances past the whole command.
    pub fn command(&mut self) -> Result<(u8, Reader<'a>), TraciError> {
        let start = self.pos;
        let short = self.u8()? as usize;
        let total = if short == 0 {
            let n = self.len()?;
            if n < 6 {
                return Err(TraciError::Malformed(format!(
                    "long command length {n} < 6 at offset {start}"
                )));
            }
            n
        } else {
            if short < 2 {
                return Err(TraciError::Malformed(format!(
                    "command length {short} < 2 at offset {start}"
                )));
            }
            short
        };
        let header = self.pos - start;
        let id = self.u8()?;
        let body = self.take(total - header - 1)?;
        Ok((id, Reader::new(body)))
    }
    /// A status response for command `expected`: Ok, or the error SUMO sent.
    pub fn status(&mut self, expected: u8) -> Result<(), TraciError> {
        let (id, mut body) = self.command()?;
        let result = body.u8()?;
        let message = body.str()?;
        if id != expected {
            return Err(TraciError::Malformed(format!(
                "status for command 0x{id:02x}, expected 0x{expected:02x}"
            )));
        }
        match result {
            0x00 => Ok(()),
            0x01 => Err(TraciError::Status {
                cmd: id,
                kind: "not implemented",
                message: message.to_owned(),
            }),
            0xff => Err(TraciError::Status {
                cmd: id,
                kind: "an error",
                message: message.to_owned(),
            }),
            r => Err(TraciError::Malformed(format!(
                "unknown status result 0x{r:02x} for command 0x{id:02x}"
            ))),
        }
    }
    /// A typed numeric value (int, double, byte, ubyte) as f64.
    pub fn typed_number(&mut self) -> Result<f64, TraciError> {
        match self.u8()? {
            ty::INT => Ok(f64::from(self.i32()?)),
            ty::DOUBLE => self.f64(),
            ty::UBYTE => Ok(f64::from(self.u8()?)),
            ty::BYTE => Ok(f64::from(self.u8()? as i8)),
            t => Err(TraciError::Malformed(format!(
                "expected a number, got value type 0x{t:02x}"
            ))),
        }
    }
    /// Skip a typed value of a type we do not read (its error string).
    fn typed_string(&mut self) -> Result<&'a str, TraciError> {
        match self.u8()? {
            ty::STRING => self.str(),
            t => Err(TraciError::Malformed(format!(
                "expected a string, got value type 0x{t:02x}"
            ))),
        }
    }
}

/// Append a command (length byte or 0 + u32 length, id, payload).
fn push_command(out: &mut Vec<u8>, id: u8, payload: &[u8]) {
    let short = 2 + payload.len();
    if short <= 255 {
        out.push(short as u8);
    } else {
        out.push(0);
        out.extend_from_slice(&((short + 4) as u32).to_be_bytes());
    }
    out.push(id);
    out.extend_from_slice(payload);
}

fn push_str(out: &mut Vec<u8>, s: &str) {
    out.extend_from_slice(&(s.len() as u32).to_be_bytes());
    out.extend_from_slice(s.as_bytes());
}

/// Values of one variable subscription domain: `ids.len() x vars.len()`
/// numbers, refreshed by every simulation step.
#[derive(Debug, Clone)]
pub struct Subscription {
    /// The subscribe command id (e.g. [`cmd::SUBSCRIBE_LANEAREA`]).
    pub cmd: u8,
    pub vars: Vec<u8>,
    pub ids: Vec<String>,
    index: HashMap<String, usize>,
    /// Row-major: `values[obj * vars.len() + k]` (NaN for string values).
    pub values: Vec<f64>,
    /// String values, same layout (empty for numbers).
    pub texts: Vec<String>,
}

impl Subscription {
    fn new(cmd: u8, ids: Vec<String>, vars: Vec<u8>) -> Self {
        let index = ids
            .iter()
            .enumerate()
            .map(|(i, s)| (s.clone(), i))
            .collect();
        let values = vec![0.0; ids.len() * vars.len()];
        let texts = vec![String::new(); ids.len() * vars.len()];
        Self {
            cmd,
            vars,
            ids,
            index,
            values,
            texts,
        }
    }
    /// Value of variable number `k` (in subscription order) of object `obj`.
    pub fn get(&self, obj: usize, k: usize) -> f64 {
        self.values[obj * self.vars.len() + k]
    }
    /// String value of variable number `k` of object `obj`.
    pub fn text(&self, obj: usize, k: usize) -> &str {
        &self.texts[obj * self.vars.len() + k]
    }
}

/// Handle of a subscription inside a [`Client`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SubId(usize);

/// Apply one subscription response command body to the matching subscription.
fn apply_subscription(
    subs: &mut [Subscription],
    id: u8,
    mut body: Reader<'_>,
) -> Result<(), TraciError> {
    let obj = body.str()?;
    let nvars = body.u8()? as usize;
    let Some(sub) = subs
        .iter_mut()
        .find(|s| s.cmd.wrapping_add(cmd::RESPONSE_OFFSET) == id)
    else {
        return Err(TraciError::Malformed(format!(
            "subscription response 0x{id:02x} for `{obj}` matches no subscription"
        )));
    };
    let Some(&o) = sub.index.get(obj) else {
        return Err(TraciError::Malformed(format!(
            "subscription response for unknown object `{obj}`"
        )));
    };
    if nvars != sub.vars.len() {
        return Err(TraciError::Malformed(format!(
            "subscription response for `{obj}` has {nvars} variables, expected {}",
            sub.vars.len()
        )));
    }
    let nv = sub.vars.len();
    for k in 0..nvars {
        let v = body.u8()?;
        let status = body.u8()?;
        if v != sub.vars[k] {
            return Err(TraciError::Malformed(format!(
                "subscription response for `{obj}`: variable 0x{v:02x}, expected 0x{:02x}",
                sub.vars[k]
            )));
        }
        if status != 0 {
            let msg = body.typed_string()?;
            return Err(TraciError::Status {
                cmd: sub.cmd,
                kind: "a subscription error",
                message: format!("`{obj}` variable 0x{v:02x}: {msg}"),
            });
        }
        let at = o * nv + k;
        if body.buf.get(body.pos) == Some(&ty::STRING) {
            let t = body.typed_string()?;
            sub.texts[at].clear();
            sub.texts[at].push_str(t);
            sub.values[at] = f64::NAN;
        } else {
            sub.values[at] = body.typed_number()?;
        }
    }
    Ok(())
}

/// Parse a simulation-step answer: status, subscription count, responses.
pub fn parse_step_response(
    subs: &mut [Subscription],
    r: &mut Reader<'_>,
) -> Result<(), TraciError> {
    r.status(cmd::SIM_STEP)?;
    let n = r.i32()?;
    if n < 0 {
        return Err(TraciError::Malformed(format!(
            "negative subscription count {n}"
        )));
    }
    for _ in 0..n {
        let (id, body) = r.command()?;
        apply_subscription(subs, id, body)?;
    }
    Ok(())
}

/// Parse a getVersion answer into (API version, SUMO version text).
pub fn parse_version_response(r: &mut Reader<'_>) -> Result<(i32, String), TraciError> {
    r.status(cmd::GET_VERSION)?;
    let (id, mut body) = r.command()?;
    if id != cmd::GET_VERSION {
        return Err(TraciError::Malformed(format!(
            "version answer has command id 0x{id:02x}"
        )));
    }
    let api = body.i32()?;
    let text = body.str()?.to_owned();
    Ok((api, text))
}

/// Parse a get-variable answer that carries a string list.
pub fn parse_string_list_response(
    r: &mut Reader<'_>,
    get_cmd: u8,
    variable: u8,
) -> Result<Vec<String>, TraciError> {
    r.status(get_cmd)?;
    let (id, mut body) = r.command()?;
    if id != get_cmd.wrapping_add(cmd::RESPONSE_OFFSET) {
        return Err(TraciError::Malformed(format!(
            "answer to 0x{get_cmd:02x} has id 0x{id:02x}"
        )));
    }
    let v = body.u8()?;
    if v != variable {
        return Err(TraciError::Malformed(format!(
            "answer for variable 0x{v:02x}, expected 0x{variable:02x}"
        )));
    }
    let _obj = body.str()?;
    match body.u8()? {
        ty::STRINGLIST => body.string_list(),
        t => Err(TraciError::Malformed(format!(
            "expected a string list, got value type 0x{t:02x}"
        ))),
    }
}

/// A connected TraCI client. Commands are queued ([`Client::set_tl_state`],
/// [`Client::set_phase_duration`]) and sent together with the next
/// [`Client::step`] in one message.
pub struct Client {
    stream: TcpStream,
    timeout: Duration,
    out: Vec<u8>,
    payload: Vec<u8>,
    /// Ids of the queued commands (each gets a status answer).
    queued: Vec<u8>,
    inbuf: Vec<u8>,
    subs: Vec<Subscription>,
    /// Simulation time after the last step [s].
    time: f64,
}

impl Client {
    /// SUMO's default step length [s] (the environment does not change it).
    pub const STEP_LENGTH: f64 = 1.0;

    /// Wrap a connected stream; every read waits at most `timeout`.
    pub fn new(stream: TcpStream, timeout: Duration) -> Result<Self, TraciError> {
        stream.set_read_timeout(Some(timeout))?;
        stream.set_write_timeout(Some(timeout))?;
        stream.set_nodelay(true)?;
        Ok(Self {
            stream,
            timeout,
            out: Vec::with_capacity(8192),
            payload: Vec::with_capacity(256),
            queued: Vec::with_capacity(128),
            inbuf: Vec::with_capacity(1 << 16),
            subs: Vec::new(),
            time: 0.0,
        })
    }

    fn queue(&mut self, id: u8) {
        if self.out.is_empty() {
            self.out.extend_from_slice(&[0; 4]);
        }
        push_command(&mut self.out, id, &self.payload);
        self.queued.push(id);
    }

    /// Send the queued commands as one message and read the answer into
    /// `self.inbuf`.
    fn exchange(&mut self) -> Result<(), TraciError> {
        let n = self.out.len() as u32;
        self.out[..4].copy_from_slice(&n.to_be_bytes());
        let sent = self.stream.write_all(&self.out);
        self.out.clear();
        sent.map_err(|e| self.io_err(e))?;
        let mut len = [0u8; 4];
        self.stream
            .read_exact(&mut len)
            .map_err(|e| self.io_err(e))?;
        let total = u32::from_be_bytes(len) as usize;
        if !(4..=MAX_MESSAGE).contains(&total) {
            return Err(TraciError::Malformed(format!(
                "message length {total} outside 4..={MAX_MESSAGE}"
            )));
        }
        self.inbuf.resize(total - 4, 0);
        self.stream
            .read_exact(&mut self.inbuf)
            .map_err(|e| self.io_err(e))?;
        Ok(())
    }

    fn io_err(&self, e: std::io::Error) -> TraciError {
        match e.kind() {
            std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut => {
                TraciError::Timeout(self.timeout)
            }
            std::io::ErrorKind::UnexpectedEof
            | std::io::ErrorKind::ConnectionReset
            | std::io::ErrorKind::BrokenPipe => TraciError::Closed,
            _ => TraciError::Io(e),
        }
    }

    /// Check the statuses of the queued commands before the last one;
    /// returns a reader positioned at the last command's answer.
    fn check_queued(&mut self) -> Result<(Reader<'_>, u8), TraciError> {
        let mut r = Reader::new(&self.inbuf);
        let last = self
            .queued
            .pop()
            .ok_or_else(|| TraciError::Malformed("no command was queued".into()))?;
        for &id in &self.queued {
            r.status(id)?;
        }
        self.queued.clear();
        Ok((r, last))
    }

    /// Ask for the API version and check it is [`API_VERSION`]; returns
    /// SUMO's version text.
    pub fn check_version(&mut self) -> Result<String, TraciError> {
        self.payload.clear();
        self.queue(cmd::GET_VERSION);
        self.exchange()?;
        let (mut r, _) = self.check_queued()?;
        let (api, text) = parse_version_response(&mut r)?;
        if api != API_VERSION {
            return Err(TraciError::Version {
                got: api,
                version: text,
            });
        }
        Ok(text)
    }

    fn get_string_list(
        &mut self,
        get_cmd: u8,
        variable: u8,
        obj: &str,
    ) -> Result<Vec<String>, TraciError> {
        self.payload.clear();
        self.payload.push(variable);
        push_str(&mut self.payload, obj);
        self.queue(get_cmd);
        self.exchange()?;
        let (mut r, _) = self.check_queued()?;
        parse_string_list_response(&mut r, get_cmd, variable)
    }

    /// `trafficlight.getRedYellowGreenState(tls)`.
    pub fn tl_state(&mut self, tls: &str) -> Result<String, TraciError> {
        self.payload.clear();
        self.payload.push(var::TL_STATE);
        push_str(&mut self.payload, tls);
        self.queue(cmd::GET_TL);
        self.exchange()?;
        let (mut r, _) = self.check_queued()?;
        r.status(cmd::GET_TL)?;
        let (id, mut body) = r.command()?;
        if id != cmd::GET_TL + cmd::RESPONSE_OFFSET || body.u8()? != var::TL_STATE {
            return Err(TraciError::Malformed(format!(
                "unexpected answer 0x{id:02x} to getRedYellowGreenState"
            )));
        }
        let _obj = body.str()?;
        Ok(body.typed_string()?.to_owned())
    }

    /// `trafficlight.getControlledLanes(tls)`: the lane of each signal link.
    pub fn controlled_lanes(&mut self, tls: &str) -> Result<Vec<String>, TraciError> {
        self.get_string_list(cmd::GET_TL, var::TL_CONTROLLED_LANES, tls)
    }

    /// The id list of a domain, e.g. `(cmd::GET_LANE)` for all lanes.
    pub fn id_list(&mut self, get_cmd: u8) -> Result<Vec<String>, TraciError> {
        self.get_string_list(get_cmd, var::ID_LIST, "")
    }

    /// Subscribe `vars` of every object in `ids` (one message); the current
    /// values are read from the answers at once, later ones from each step.
    pub fn subscribe(
        &mut self,
        subscribe_cmd: u8,
        ids: Vec<String>,
        vars: Vec<u8>,
    ) -> Result<SubId, TraciError> {
        if vars.is_empty() || vars.len() > 255 {
            return Err(TraciError::Malformed(
                "1..=255 variables per subscription".into(),
            ));
        }
        for id in &ids {
            self.payload.clear();
            // Begin and end time (doubles): the whole simulation.
            self.payload.extend_from_slice(&0f64.to_be_bytes());
            self.payload.extend_from_slice(&1e9f64.to_be_bytes());
            push_str(&mut self.payload, id);
            self.payload.push(vars.len() as u8);
            self.payload.extend_from_slice(&vars);
            self.queue(subscribe_cmd);
        }
        let mut sub = Subscription::new(subscribe_cmd, ids, vars);
        if sub.ids.is_empty() {
            self.subs.push(sub);
            return Ok(SubId(self.subs.len() - 1));
        }
        self.exchange()?;
        let mut r = Reader::new(&self.inbuf);
        for &id in &self.queued {
            r.status(id)?;
            let (rid, body) = r.command()?;
            apply_subscription(std::slice::from_mut(&mut sub), rid, body)?;
        }
        self.queued.clear();
        self.subs.push(sub);
        Ok(SubId(self.subs.len() - 1))
    }

    /// The values of a subscription (as of the last step).
    pub fn subscription(&self, id: SubId) -> &Subscription {
        &self.subs[id.0]
    }

    /// Queue `trafficlight.setRedYellowGreenState(tls, state)`.
    pub fn set_tl_state(&mut self, tls: &str, state: &str) {
        self.payload.clear();
        self.payload.push(var::TL_STATE);
        push_str(&mut self.payload, tls);
        self.payload.push(ty::STRING);
        push_str(&mut self.payload, state);
        self.queue(cmd::SET_TL);
    }

    /// Queue `trafficlight.setPhase(tls, index)`: the running program
    /// jumps to its phase `index`, which starts now.
    pub fn set_phase(&mut self, tls: &str, index: i32) {
        self.payload.clear();
        self.payload.push(var::TL_PHASE_INDEX);
        push_str(&mut self.payload, tls);
        self.payload.push(ty::INT);
        self.payload.extend_from_slice(&index.to_be_bytes());
        self.queue(cmd::SET_TL);
    }

    /// Queue `trafficlight.setPhaseDuration(tls, seconds)`.
    pub fn set_phase_duration(&mut self, tls: &str, seconds: f64) {
        self.payload.clear();
        self.payload.push(var::TL_PHASE_DURATION);
        push_str(&mut self.payload, tls);
        self.payload.push(ty::DOUBLE);
        self.payload.extend_from_slice(&seconds.to_be_bytes());
        self.queue(cmd::SET_TL);
    }

    /// Send the queued commands and `simulationStep(target)` (simulate up
    /// to `target` seconds) in one message; refreshes the subscriptions
    /// from the answer.
    ///
    /// Queued commands may only travel with a step of one simulation step
    /// ([`Client::STEP_LENGTH`]): when the target lies further ahead, SUMO
    /// 1.15 discards their status answers at the intermediate steps (its
    /// server resets the pending output after each step in which the client
    /// is not due), so the answer could not be checked. Such a step is
    /// refused; send the commands with a one-step target first.
    pub fn step(&mut self, target: f64) -> Result<(), TraciError> {
        if !self.queued.is_empty() && target > self.time + Self::STEP_LENGTH + 1e-9 {
            return Err(TraciError::Malformed(format!(
                "commands must be sent with a one-step simulationStep (now {} s, target {target} s)",
                self.time
            )));
        }
        self.payload.clear();
        self.payload.extend_from_slice(&target.to_be_bytes());
        self.queue(cmd::SIM_STEP);
        self.exchange()?;
        let mut r = Reader::new(&self.inbuf);
        let last = self.queued.len() - 1;
        for &id in &self.queued[..last] {
            r.status(id)?;
        }
        self.queued.clear();
        parse_step_response(&mut self.subs, &mut r)?;
        self.time = self.time.max(target);
        Ok(())
    }

    /// Like [`Client::step`], but the target may lie several simulation
    /// steps ahead of queued commands. SUMO 1.15 then drops the commands'
    /// status answers (they are checked when present): the caller must
    /// confirm their effect otherwise, e.g. through a subscription of the
    /// state it set. Saves a round trip per multi-second step.
    pub fn step_unconfirmed(&mut self, target: f64) -> Result<(), TraciError> {
        let one_step = target <= self.time + Self::STEP_LENGTH + 1e-9;
        self.payload.clear();
        self.payload.extend_from_slice(&target.to_be_bytes());
        self.queue(cmd::SIM_STEP);
        self.exchange()?;
        let mut r = Reader::new(&self.inbuf);
        let last = self.queued.len() - 1;
        for &id in &self.queued[..last] {
            // The step's own status first: the others were dropped.
            let mut peek = r.clone();
            if !one_step && matches!(peek.command(), Ok((cmd::SIM_STEP, _))) {
                break;
            }
            r.status(id)?;
        }
        self.queued.clear();
        parse_step_response(&mut self.subs, &mut r)?;
        self.time = self.time.max(target);
        Ok(())
    }

    /// Send `close` and wait for its status (SUMO then ends).
    pub fn close(&mut self) -> Result<(), TraciError> {
        self.out.clear();
        self.queued.clear();
        self.payload.clear();
        self.queue(cmd::CLOSE);
        self.exchange()?;
        let (mut r, last) = self.check_queued()?;
        r.status(last)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn be32(n: i32) -> [u8; 4] {
        n.to_be_bytes()
    }

    /// Status response: length, id, result, description string.
    fn status(id: u8, result: u8, msg: &str) -> Vec<u8> {
        let mut v = vec![(7 + msg.len()) as u8, id, result];
        v.extend_from_slice(&be32(msg.len() as i32));
        v.extend_from_slice(msg.as_bytes());
        v
    }

    #[test]
    fn version_response_from_the_protocol_layout() {
        // status(0x00 OK, "") + [len][0x00][int 20]["SUMO 1.15.0"]
        let mut b = status(0x00, 0x00, "");
        let text = b"SUMO 1.15.0";
        b.push((1 + 1 + 4 + 4 + text.len()) as u8);
        b.push(0x00);
        b.extend_from_slice(&be32(20));
        b.extend_from_slice(&be32(text.len() as i32));
        b.extend_from_slice(text);
        let (api, t) = parse_version_response(&mut Reader::new(&b)).unwrap();
        assert_eq!((api, t.as_str()), (20, "SUMO 1.15.0"));
    }

    #[test]
    fn status_error_carries_sumos_message() {
        let b = status(0xc2, 0xff, "Traffic light 'x' is not known");
        match Reader::new(&b).status(0xc2) {
            Err(TraciError::Status { cmd, kind, message }) => {
                assert_eq!((cmd, kind), (0xc2, "an error"));
                assert_eq!(message, "Traffic light 'x' is not known");
            }
            other => panic!("{other:?}"),
        }
        let b = status(0xc2, 0x01, "");
        assert!(matches!(
            Reader::new(&b).status(0xc2),
            Err(TraciError::Status {
                kind: "not implemented",
                ..
            })
        ));
        // A status for another command is a protocol violation.
        let b = status(0xc2, 0x00, "");
        assert!(matches!(
            Reader::new(&b).status(0x02),
            Err(TraciError::Malformed(_))
        ));
    }

    /// One lane-area subscription response: id, 2 variables as ints.
    fn sub_response(obj: &str, veh: i32, halt: i32) -> Vec<u8> {
        let mut body = Vec::new();
        body.extend_from_slice(&be32(obj.len() as i32));
        body.extend_from_slice(obj.as_bytes());
        body.push(2);
        for (v, x) in [(0x10u8, veh), (0x14, halt)] {
            body.extend_from_slice(&[v, 0x00, 0x09]);
            body.extend_from_slice(&be32(x));
        }
        let mut v = vec![(2 + body.len()) as u8, 0xed];
        v.extend_from_slice(&body);
        v
    }

    fn lanearea_sub() -> Subscription {
        Subscription::new(
            cmd::SUBSCRIBE_LANEAREA,
            vec!["np1_nt1_0".into(), "nt2_nt1_1".into()],
            vec![0x10, 0x14],
        )
    }

    #[test]
    fn step_response_updates_subscriptions() {
        let mut b = status(0x02, 0x00, "");
        b.extend_from_slice(&be32(2));
        b.extend(sub_response("nt2_nt1_1", 7, 3));
        b.extend(sub_response("np1_nt1_0", 4, 0));
        let mut subs = [lanearea_sub()];
        let mut r = Reader::new(&b);
        parse_step_response(&mut subs, &mut r).unwrap();
        assert_eq!(r.remaining(), 0);
        assert_eq!(subs[0].values, vec![4.0, 0.0, 7.0, 3.0]);
        assert_eq!(subs[0].get(1, 1), 3.0);
    }

    #[test]
    fn long_commands_use_the_zero_length_form() {
        let payload = vec![7u8; 300];
        let mut out = Vec::new();
        push_command(&mut out, 0xab, &payload);
        assert_eq!(out[0], 0);
        assert_eq!(&out[1..5], &be32(306));
        let (id, body) = Reader::new(&out).command().unwrap();
        assert_eq!((id, body.remaining()), (0xab, 300));
        let mut out = Vec::new();
        push_command(&mut out, 0x02, &1.5f64.to_be_bytes());
        assert_eq!(out, [10, 0x02, 0x3f, 0xf8, 0, 0, 0, 0, 0, 0]);
    }

    #[test]
    fn set_state_command_bytes() {
        // What the documentation's "Change Traffic Lights State" layout gives
        // for setRedYellowGreenState("nt1", "GGgr").
        let mut payload = vec![0x20];
        push_str(&mut payload, "nt1");
        payload.push(0x0c);
        push_str(&mut payload, "GGgr");
        let mut out = Vec::new();
        push_command(&mut out, 0xc2, &payload);
        let want: Vec<u8> = [
            &[19u8, 0xc2, 0x20][..],
            &be32(3),
            b"nt1",
            &[0x0c],
            &be32(4),
            b"GGgr",
        ]
        .concat();
        assert_eq!(out, want);
    }

    #[test]
    fn set_phase_travels_with_the_step_in_one_message() {
        // A fake SUMO on loopback: record the client's message, answer the
        // step (status OK, no subscriptions).
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = l.local_addr().unwrap();
        let server = std::thread::spawn(move || {
            let (mut s, _) = l.accept().unwrap();
            let mut len = [0u8; 4];
            s.read_exact(&mut len).unwrap();
            let mut rest = vec![0u8; u32::from_be_bytes(len) as usize - 4];
            s.read_exact(&mut rest).unwrap();
            let mut answer = status(0x02, 0x00, "");
            answer.extend_from_slice(&be32(0));
            s.write_all(&((answer.len() + 4) as u32).to_be_bytes())
                .unwrap();
            s.write_all(&answer).unwrap();
            [&len[..], &rest].concat()
        });
        let stream = TcpStream::connect(addr).unwrap();
        let mut c = Client::new(stream, Duration::from_secs(10)).unwrap();
        c.set_phase("nt1", 7);
        c.step_unconfirmed(5.0).unwrap();
        // The documentation's layouts: setPhase = [15][0xc2][0x22]["nt1"]
        // [int 0x09][7]; simulationStep = [10][0x02][double 5.0]; the
        // message length 4 + 15 + 10.
        let want: Vec<u8> = [
            &be32(29)[..],
            &[15, 0xc2, 0x22],
            &be32(3),
            b"nt1",
            &[0x09],
            &be32(7),
            &[10, 0x02],
            &5.0f64.to_be_bytes(),
        ]
        .concat();
        assert_eq!(server.join().unwrap(), want);
    }

    #[test]
    fn string_list_response() {
        let mut b = status(0xa2, 0x00, "");
        let mut body = vec![0x26];
        body.extend_from_slice(&be32(3));
        body.extend_from_slice(b"nt1");
        body.push(0x0e);
        body.extend_from_slice(&be32(2));
        for s in ["a_0", "b_1"] {
            body.extend_from_slice(&be32(3));
            body.extend_from_slice(s.as_bytes());
        }
        b.push((2 + body.len()) as u8);
        b.push(0xb2);
        b.extend(body);
        let l = parse_string_list_response(&mut Reader::new(&b), 0xa2, 0x26).unwrap();
        assert_eq!(l, ["a_0", "b_1"]);
    }

    #[test]
    fn truncated_and_malformed_inputs_are_errors() {
        let mut b = status(0x02, 0x00, "");
        b.extend_from_slice(&be32(1));
        let full = sub_response("np1_nt1_0", 1, 1);
        b.extend_from_slice(&full[..full.len() - 2]);
        let mut subs = [lanearea_sub()];
        assert!(parse_step_response(&mut subs, &mut Reader::new(&b)).is_err());
        // Unknown object id.
        let mut b = status(0x02, 0x00, "");
        b.extend_from_slice(&be32(1));
        b.extend(sub_response("nope", 1, 1));
        assert!(matches!(
            parse_step_response(&mut subs, &mut Reader::new(&b)),
            Err(TraciError::Malformed(_))
        ));
        // Command length 1 (shorter than its own header).
        assert!(Reader::new(&[1, 0]).command().is_err());
        assert!(Reader::new(&[0, 0, 0, 0, 3, 9]).command().is_err());
    }

    proptest! {
        #[test]
        fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
            let mut subs = [lanearea_sub()];
            let _ = parse_step_response(&mut subs, &mut Reader::new(&bytes));
            let _ = parse_version_response(&mut Reader::new(&bytes));
            let _ = parse_string_list_response(&mut Reader::new(&bytes), 0xa2, 0x26);
            let mut r = Reader::new(&bytes);
            while r.command().is_ok() {}
        }

        #[test]
        fn mutated_step_responses_never_panic(
            flips in proptest::collection::vec((0usize..64, any::<u8>()), 1..6)
        ) {
            let mut b = status(0x02, 0x00, "");
            b.extend_from_slice(&be32(2));
            b.extend(sub_response("nt2_nt1_1", 7, 3));
            b.extend(sub_response("np1_nt1_0", 4, 0));
            for (i, x) in flips {
                let n = b.len();
                b[i % n] = x;
            }
            let mut subs = [lanearea_sub()];
            let _ = parse_step_response(&mut subs, &mut Reader::new(&b));
        }
    }
}
