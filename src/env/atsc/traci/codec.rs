//! The TraCI byte codec: the commands the traffic-signal environment sends
//! ([`Command`]) and the answers it reads ([`Response`]), each with
//! `encode` / `decode`. Pure functions of bytes (no I/O), so they are
//! property-tested and fuzzed (`src/env/atsc/fuzz`).
//!
//! Wire format (SUMO documentation, "TraCI/Protocol"): all integers are
//! big-endian. A message is a `u32` total length (itself included) followed
//! by commands; a command is a length byte covering the whole command (or a
//! zero byte and a `u32` length for commands longer than 255 bytes), the
//! command id and its payload. Every command is answered by a status
//! (`id`, result byte 0x00 OK / 0x01 not implemented / 0xFF error, a
//! description string), possibly followed by a response command (a get
//! result, a subscription result). Strings are a `u32` length plus bytes.
//!
//! Decoding never panics and never allocates more than the input could
//! hold: every length is checked against the bytes that remain.

use super::TraciError;

/// Command ids (SUMO's TraCIConstants.h).
mod id {
    pub(super) const GET_VERSION: u8 = 0x00;
    pub(super) const SIM_STEP: u8 = 0x02;
    pub(super) const CLOSE: u8 = 0x7f;
    pub(super) const GET_TL: u8 = 0xa2;
    pub(super) const GET_LANE: u8 = 0xa3;
    pub(super) const GET_LANEAREA: u8 = 0xad;
    pub(super) const SET_TL: u8 = 0xc2;
    pub(super) const SET_GUI: u8 = 0xcc;
    pub(super) const SUBSCRIBE_TL: u8 = 0xd2;
    pub(super) const SUBSCRIBE_LANE: u8 = 0xd3;
    pub(super) const SUBSCRIBE_LANEAREA: u8 = 0xdd;
    /// A get answer / subscription answer has the request id + 0x10.
    pub(super) const RESPONSE_OFFSET: u8 = 0x10;
}

/// Value type tags.
mod ty {
    pub(super) const UBYTE: u8 = 0x07;
    pub(super) const BYTE: u8 = 0x08;
    pub(super) const INT: u8 = 0x09;
    pub(super) const DOUBLE: u8 = 0x0b;
    pub(super) const STRING: u8 = 0x0c;
    pub(super) const STRINGLIST: u8 = 0x0e;
    pub(super) const COMPOUND: u8 = 0x0f;
}

/// Status result bytes.
const STATUS_OK: u8 = 0x00;
const STATUS_NOT_IMPLEMENTED: u8 = 0x01;
const STATUS_ERROR: u8 = 0xff;

/// Begin and end [s] of every subscription: the whole simulation.
pub(crate) const SUBSCRIBE_BEGIN: f64 = 0.0;
pub(crate) const SUBSCRIBE_END: f64 = 1e9;

/// An object domain of SUMO (the environment uses three).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Domain {
    TrafficLight,
    Lane,
    /// Lane-area detectors (E2).
    LaneArea,
}

impl Domain {
    const ALL: [Domain; 3] = [Domain::TrafficLight, Domain::Lane, Domain::LaneArea];
    fn get_id(self) -> u8 {
        match self {
            Domain::TrafficLight => id::GET_TL,
            Domain::Lane => id::GET_LANE,
            Domain::LaneArea => id::GET_LANEAREA,
        }
    }
    pub(crate) fn subscribe_id(self) -> u8 {
        match self {
            Domain::TrafficLight => id::SUBSCRIBE_TL,
            Domain::Lane => id::SUBSCRIBE_LANE,
            Domain::LaneArea => id::SUBSCRIBE_LANEAREA,
        }
    }
    fn from_get(b: u8) -> Option<Self> {
        Self::ALL.into_iter().find(|d| d.get_id() == b)
    }
    fn from_subscribe(b: u8) -> Option<Self> {
        Self::ALL.into_iter().find(|d| d.subscribe_id() == b)
    }
}

/// A variable the environment reads (SUMO's variable ids).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Var {
    /// The ids of a domain's objects (0x00).
    IdList,
    /// Vehicles in the last step (0x10).
    VehicleNumber,
    /// Halting vehicles in the last step (0x14).
    HaltingNumber,
    /// Accumulated waiting time of a lane's vehicles (0x7a).
    WaitingTime,
    /// A signal's red-yellow-green state (0x20).
    TlState,
    /// A signal's controlled lanes (0x26).
    TlControlledLanes,
    /// The running program's phase index (0x28).
    TlCurrentPhase,
}

impl Var {
    const ALL: [Var; 7] = [
        Var::IdList,
        Var::VehicleNumber,
        Var::HaltingNumber,
        Var::WaitingTime,
        Var::TlState,
        Var::TlControlledLanes,
        Var::TlCurrentPhase,
    ];
    pub(crate) fn byte(self) -> u8 {
        match self {
            Var::IdList => 0x00,
            Var::VehicleNumber => 0x10,
            Var::HaltingNumber => 0x14,
            Var::WaitingTime => 0x7a,
            Var::TlState => 0x20,
            Var::TlControlledLanes => 0x26,
            Var::TlCurrentPhase => 0x28,
        }
    }
    fn from_byte(b: u8) -> Result<Self, TraciError> {
        Self::ALL
            .into_iter()
            .find(|v| v.byte() == b)
            .ok_or_else(|| TraciError::Malformed(format!("unknown variable 0x{b:02x}")))
    }
}

/// What a traffic-light set command changes (`trafficlight.set...`).
#[derive(Debug, Clone, PartialEq)]
pub enum TlSet {
    /// `setRedYellowGreenState` (variable 0x20, a string).
    State(String),
    /// `setPhase`: jump to a phase of the running program (0x22, an int).
    Phase(i32),
    /// `setPhaseDuration` [s] (0x24, a double).
    PhaseDuration(f64),
}

const TL_STATE: u8 = 0x20;
const TL_PHASE_INDEX: u8 = 0x22;
const TL_PHASE_DURATION: u8 = 0x24;
/// `gui.screenshot`'s variable (Change GUI State, 0xcc).
const GUI_SCREENSHOT: u8 = 0xa5;

/// A command the client sends.
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    /// `getVersion`.
    GetVersion,
    /// `simulationStep(target)`: simulate up to `target` seconds.
    SimulationStep { target: f64 },
    /// A traffic-light set command.
    SetTl { tls: String, set: TlSet },
    /// A get-variable command, e.g. `trafficlight.getControlledLanes`.
    Get {
        domain: Domain,
        var: Var,
        object: String,
    },
    /// A variable subscription of one object (1..=255 variables).
    Subscribe {
        domain: Domain,
        begin: f64,
        end: f64,
        object: String,
        vars: Vec<Var>,
    },
    /// `gui.screenshot(view, file, width, height)` (sumo-gui only): the
    /// view is saved to `file` once the next simulation step is drawn;
    /// -1 for a size keeps the view's own.
    Screenshot {
        view: String,
        file: String,
        width: i32,
        height: i32,
    },
    /// `close`: SUMO ends the simulation.
    Close,
}

/// A typed value.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    UByte(u8),
    Byte(i8),
    Int(i32),
    Double(f64),
    String(String),
    StringList(Vec<String>),
}

/// How SUMO took a command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StatusKind {
    Ok,
    NotImplemented,
    Error,
}

/// The status answer every command gets.
#[derive(Debug, Clone, PartialEq)]
pub struct Status {
    /// The command id it answers.
    pub command: u8,
    pub kind: StatusKind,
    pub description: String,
}

impl Status {
    /// Ok, or SUMO's complaint as an error.
    pub(crate) fn check(&self) -> Result<(), TraciError> {
        let kind = match self.kind {
            StatusKind::Ok => return Ok(()),
            StatusKind::NotImplemented => "not implemented",
            StatusKind::Error => "an error",
        };
        Err(TraciError::Status {
            cmd: self.command,
            kind,
            message: self.description.clone(),
        })
    }
}

/// One object's values in a subscription answer: per variable, its value
/// or SUMO's error text.
#[derive(Debug, Clone, PartialEq)]
pub struct SubscriptionResult {
    pub domain: Domain,
    pub object: String,
    pub values: Vec<(Var, Result<Value, String>)>,
}

/// The answer to one command.
#[derive(Debug, Clone, PartialEq)]
pub enum Response {
    /// The status alone: the whole answer to a set or close command, or
    /// to any command SUMO refused (kind not [`StatusKind::Ok`]).
    Status(Status),
    /// getVersion's answer (after an OK status).
    Version { api: i32, sumo: String },
    /// A get command's answer (after an OK status).
    Value {
        domain: Domain,
        var: Var,
        object: String,
        value: Value,
    },
    /// A subscribe command's answer: the current values.
    Subscribed(SubscriptionResult),
    /// simulationStep's answer: every subscription's new values.
    Step(Vec<SubscriptionResult>),
}

/// A bounds-checked reader over received bytes.
#[derive(Debug, Clone)]
pub(crate) struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    pub(crate) fn new(buf: &'a [u8]) -> Self {
        Self { buf, pos: 0 }
    }
    /// Bytes not read yet.
    pub(crate) fn remaining(&self) -> usize {
        self.buf.len() - self.pos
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
    fn u8(&mut self) -> Result<u8, TraciError> {
        Ok(self.take(1)?[0])
    }
    fn i32(&mut self) -> Result<i32, TraciError> {
        let b = self.take(4)?;
        Ok(i32::from_be_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn f64(&mut self) -> Result<f64, TraciError> {
        let mut a = [0u8; 8];
        a.copy_from_slice(self.take(8)?);
        Ok(f64::from_be_bytes(a))
    }
    fn len(&mut self) -> Result<usize, TraciError> {
        let n = self.i32()?;
        usize::try_from(n).map_err(|_| TraciError::Malformed(format!("negative length {n}")))
    }
    /// A string (u32 length + bytes); SUMO sends ASCII ids.
    fn str(&mut self) -> Result<&'a str, TraciError> {
        let n = self.len()?;
        let b = self.take(n)?;
        std::str::from_utf8(b).map_err(|_| TraciError::Malformed("a string is not UTF-8".into()))
    }
    fn string_list(&mut self) -> Result<Vec<String>, TraciError> {
        let n = self.len()?;
        // Each string needs at least 4 bytes: reject absurd counts before
        // allocating.
        if n > self.remaining() / 4 {
            return Err(TraciError::Truncated {
                at: self.pos,
                needed: n.saturating_mul(4) - self.remaining(),
            });
        }
        (0..n).map(|_| self.str().map(str::to_owned)).collect()
    }
    /// A command header: (command id, the command's body reader); advances
    /// past the whole command.
    fn command(&mut self) -> Result<(u8, Reader<'a>), TraciError> {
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
    /// Whether the next command has id `want` (without reading it).
    pub(crate) fn next_is(&self, want: u8) -> bool {
        matches!(self.clone().command(), Ok((id, _)) if id == want)
    }
    fn status(&mut self) -> Result<Status, TraciError> {
        let (command, mut body) = self.command()?;
        let result = body.u8()?;
        let description = body.str()?.to_owned();
        let kind = match result {
            STATUS_OK => StatusKind::Ok,
            STATUS_NOT_IMPLEMENTED => StatusKind::NotImplemented,
            STATUS_ERROR => StatusKind::Error,
            r => {
                return Err(TraciError::Malformed(format!(
                    "unknown status result 0x{r:02x} for command 0x{command:02x}"
                )));
            }
        };
        Ok(Status {
            command,
            kind,
            description,
        })
    }
    fn value(&mut self) -> Result<Value, TraciError> {
        Ok(match self.u8()? {
            ty::UBYTE => Value::UByte(self.u8()?),
            ty::BYTE => Value::Byte(self.u8()? as i8),
            ty::INT => Value::Int(self.i32()?),
            ty::DOUBLE => Value::Double(self.f64()?),
            ty::STRING => Value::String(self.str()?.to_owned()),
            ty::STRINGLIST => Value::StringList(self.string_list()?),
            t => {
                return Err(TraciError::Malformed(format!(
                    "unknown value type 0x{t:02x}"
                )));
            }
        })
    }
    fn typed_string(&mut self) -> Result<&'a str, TraciError> {
        match self.u8()? {
            ty::STRING => self.str(),
            t => Err(TraciError::Malformed(format!(
                "expected a string, got value type 0x{t:02x}"
            ))),
        }
    }
    /// One subscription answer command (id = subscribe id + 0x10).
    fn subscription(&mut self) -> Result<SubscriptionResult, TraciError> {
        let (rid, mut body) = self.command()?;
        let domain =
            Domain::from_subscribe(rid.wrapping_sub(id::RESPONSE_OFFSET)).ok_or_else(|| {
                TraciError::Malformed(format!(
                    "subscription answer 0x{rid:02x} is of no subscribed domain"
                ))
            })?;
        let object = body.str()?.to_owned();
        let n = body.u8()?;
        let mut values = Vec::with_capacity(usize::from(n));
        for _ in 0..n {
            let var = Var::from_byte(body.u8()?)?;
            let status = body.u8()?;
            let v = if status == STATUS_OK {
                Ok(body.value()?)
            } else {
                Err(body.typed_string()?.to_owned())
            };
            values.push((var, v));
        }
        Ok(SubscriptionResult {
            domain,
            object,
            values,
        })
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

fn push_value(out: &mut Vec<u8>, v: &Value) {
    match v {
        Value::UByte(x) => out.extend_from_slice(&[ty::UBYTE, *x]),
        Value::Byte(x) => out.extend_from_slice(&[ty::BYTE, *x as u8]),
        Value::Int(x) => {
            out.push(ty::INT);
            out.extend_from_slice(&x.to_be_bytes());
        }
        Value::Double(x) => {
            out.push(ty::DOUBLE);
            out.extend_from_slice(&x.to_be_bytes());
        }
        Value::String(s) => {
            out.push(ty::STRING);
            push_str(out, s);
        }
        Value::StringList(l) => {
            out.push(ty::STRINGLIST);
            out.extend_from_slice(&(l.len() as u32).to_be_bytes());
            for s in l {
                push_str(out, s);
            }
        }
    }
}

impl Command {
    /// The command id (what its status answers name).
    pub(crate) fn id(&self) -> u8 {
        match self {
            Command::GetVersion => id::GET_VERSION,
            Command::SimulationStep { .. } => id::SIM_STEP,
            Command::SetTl { .. } => id::SET_TL,
            Command::Get { domain, .. } => domain.get_id(),
            Command::Subscribe { domain, .. } => domain.subscribe_id(),
            Command::Screenshot { .. } => id::SET_GUI,
            Command::Close => id::CLOSE,
        }
    }

    /// Append this command's bytes to `out` (a message body). A
    /// subscription of more than 255 variables cannot be written (its
    /// count is a byte): refused.
    pub fn encode(&self, out: &mut Vec<u8>) -> Result<(), TraciError> {
        let mut p = Vec::new();
        match self {
            Command::GetVersion | Command::Close => {}
            Command::SimulationStep { target } => p.extend_from_slice(&target.to_be_bytes()),
            Command::SetTl { tls, set } => {
                let var = match set {
                    TlSet::State(_) => TL_STATE,
                    TlSet::Phase(_) => TL_PHASE_INDEX,
                    TlSet::PhaseDuration(_) => TL_PHASE_DURATION,
                };
                p.push(var);
                push_str(&mut p, tls);
                match set {
                    TlSet::State(s) => push_value(&mut p, &Value::String(s.clone())),
                    TlSet::Phase(i) => push_value(&mut p, &Value::Int(*i)),
                    TlSet::PhaseDuration(d) => push_value(&mut p, &Value::Double(*d)),
                }
            }
            Command::Get { var, object, .. } => {
                p.push(var.byte());
                push_str(&mut p, object);
            }
            Command::Subscribe {
                begin,
                end,
                object,
                vars,
                ..
            } => {
                let n = u8::try_from(vars.len())
                    .ok()
                    .filter(|&n| n > 0)
                    .ok_or_else(|| {
                        TraciError::Malformed(format!(
                            "a subscription has {} variables: allowed 1..=255",
                            vars.len()
                        ))
                    })?;
                p.extend_from_slice(&begin.to_be_bytes());
                p.extend_from_slice(&end.to_be_bytes());
                push_str(&mut p, object);
                p.push(n);
                p.extend(vars.iter().map(|v| v.byte()));
            }
            Command::Screenshot {
                view,
                file,
                width,
                height,
            } => {
                // SUMO 1.15 takes a compound of three: file, width, height.
                p.push(GUI_SCREENSHOT);
                push_str(&mut p, view);
                p.push(ty::COMPOUND);
                p.extend_from_slice(&3i32.to_be_bytes());
                push_value(&mut p, &Value::String(file.clone()));
                push_value(&mut p, &Value::Int(*width));
                push_value(&mut p, &Value::Int(*height));
            }
        }
        push_command(out, self.id(), &p);
        Ok(())
    }

    /// Read one command from the start of `bytes`; returns it and the
    /// bytes it took. (The client never reads commands: this is the
    /// encoder's inverse, for tests and fake SUMO peers.)
    pub fn decode(bytes: &[u8]) -> Result<(Command, usize), TraciError> {
        let mut r = Reader::new(bytes);
        let (cid, mut b) = r.command()?;
        let c = match cid {
            id::GET_VERSION => Command::GetVersion,
            id::CLOSE => Command::Close,
            id::SIM_STEP => Command::SimulationStep { target: b.f64()? },
            id::SET_TL => {
                let var = b.u8()?;
                let tls = b.str()?.to_owned();
                let set = match (var, b.value()?) {
                    (TL_STATE, Value::String(s)) => TlSet::State(s),
                    (TL_PHASE_INDEX, Value::Int(i)) => TlSet::Phase(i),
                    (TL_PHASE_DURATION, Value::Double(d)) => TlSet::PhaseDuration(d),
                    (v, x) => {
                        return Err(TraciError::Malformed(format!(
                            "traffic-light set of variable 0x{v:02x} with {x:?}"
                        )));
                    }
                };
                Command::SetTl { tls, set }
            }
            id::SET_GUI => {
                let var = b.u8()?;
                let view = b.str()?.to_owned();
                if var != GUI_SCREENSHOT || b.u8()? != ty::COMPOUND || b.i32()? != 3 {
                    return Err(TraciError::Malformed(format!(
                        "GUI set of variable 0x{var:02x}: only a screenshot (0xa5, a compound of file, width, height) is known"
                    )));
                }
                match (b.value()?, b.value()?, b.value()?) {
                    (Value::String(file), Value::Int(width), Value::Int(height)) => {
                        Command::Screenshot {
                            view,
                            file,
                            width,
                            height,
                        }
                    }
                    other => {
                        return Err(TraciError::Malformed(format!(
                            "a screenshot takes a file, a width and a height, got {other:?}"
                        )));
                    }
                }
            }
            c => {
                if let Some(domain) = Domain::from_get(c) {
                    let var = Var::from_byte(b.u8()?)?;
                    let object = b.str()?.to_owned();
                    Command::Get {
                        domain,
                        var,
                        object,
                    }
                } else if let Some(domain) = Domain::from_subscribe(c) {
                    let begin = b.f64()?;
                    let end = b.f64()?;
                    let object = b.str()?.to_owned();
                    let n = b.u8()?;
                    if n == 0 {
                        return Err(TraciError::Malformed(
                            "a subscription of no variables".into(),
                        ));
                    }
                    let vars = (0..n)
                        .map(|_| b.u8().and_then(Var::from_byte))
                        .collect::<Result<_, _>>()?;
                    Command::Subscribe {
                        domain,
                        begin,
                        end,
                        object,
                        vars,
                    }
                } else {
                    return Err(TraciError::Malformed(format!("unknown command 0x{c:02x}")));
                }
            }
        };
        if b.remaining() != 0 {
            return Err(TraciError::Malformed(format!(
                "{} stray bytes after command 0x{cid:02x}",
                b.remaining()
            )));
        }
        Ok((c, r.pos))
    }
}

fn push_status(out: &mut Vec<u8>, s: &Status) {
    let mut p = vec![match s.kind {
        StatusKind::Ok => STATUS_OK,
        StatusKind::NotImplemented => STATUS_NOT_IMPLEMENTED,
        StatusKind::Error => STATUS_ERROR,
    }];
    push_str(&mut p, &s.description);
    push_command(out, s.command, &p);
}

fn ok(command: u8) -> Status {
    Status {
        command,
        kind: StatusKind::Ok,
        description: String::new(),
    }
}

fn push_subscription(out: &mut Vec<u8>, s: &SubscriptionResult) -> Result<(), TraciError> {
    let n = u8::try_from(s.values.len()).map_err(|_| {
        TraciError::Malformed(format!(
            "a subscription answer of {} variables: allowed 0..=255",
            s.values.len()
        ))
    })?;
    let mut p = Vec::new();
    push_str(&mut p, &s.object);
    p.push(n);
    for (var, v) in &s.values {
        p.push(var.byte());
        match v {
            Ok(v) => {
                p.push(STATUS_OK);
                push_value(&mut p, v);
            }
            Err(e) => {
                p.push(STATUS_ERROR);
                push_value(&mut p, &Value::String(e.clone()));
            }
        }
    }
    push_command(
        out,
        s.domain.subscribe_id().wrapping_add(id::RESPONSE_OFFSET),
        &p,
    );
    Ok(())
}

impl Response {
    /// Append this answer to `command` as SUMO writes it (the status,
    /// then what follows it). What a fake SUMO peer sends.
    pub fn encode(&self, command: &Command, out: &mut Vec<u8>) -> Result<(), TraciError> {
        let cid = command.id();
        match self {
            Response::Status(s) => push_status(out, s),
            Response::Version { api, sumo } => {
                push_status(out, &ok(cid));
                let mut p = api.to_be_bytes().to_vec();
                push_str(&mut p, sumo);
                push_command(out, id::GET_VERSION, &p);
            }
            Response::Value {
                domain,
                var,
                object,
                value,
            } => {
                push_status(out, &ok(cid));
                let mut p = vec![var.byte()];
                push_str(&mut p, object);
                push_value(&mut p, value);
                push_command(out, domain.get_id().wrapping_add(id::RESPONSE_OFFSET), &p);
            }
            Response::Subscribed(s) => {
                push_status(out, &ok(cid));
                push_subscription(out, s)?;
            }
            Response::Step(subs) => {
                push_status(out, &ok(cid));
                let n = i32::try_from(subs.len()).map_err(|_| {
                    TraciError::Malformed(format!("{} subscription answers", subs.len()))
                })?;
                out.extend_from_slice(&n.to_be_bytes());
                for s in subs {
                    push_subscription(out, s)?;
                }
            }
        }
        Ok(())
    }

    /// Read the answer to `command` from the start of `bytes`; returns it
    /// and the bytes it took. A status for another command, or an answer
    /// of another domain or variable than asked for, is a protocol
    /// violation; a refusal (status not OK) is [`Response::Status`].
    pub fn decode(bytes: &[u8], command: &Command) -> Result<(Response, usize), TraciError> {
        let mut r = Reader::new(bytes);
        let resp = Self::read(&mut r, command)?;
        Ok((resp, r.pos))
    }

    pub(crate) fn read(r: &mut Reader<'_>, command: &Command) -> Result<Response, TraciError> {
        let expected = command.id();
        let status = r.status()?;
        if status.command != expected {
            return Err(TraciError::Malformed(format!(
                "status for command 0x{:02x}, expected 0x{expected:02x}",
                status.command
            )));
        }
        if status.kind != StatusKind::Ok {
            return Ok(Response::Status(status));
        }
        Ok(match command {
            Command::SetTl { .. } | Command::Screenshot { .. } | Command::Close => {
                Response::Status(status)
            }
            Command::GetVersion => {
                let (rid, mut body) = r.command()?;
                if rid != id::GET_VERSION {
                    return Err(TraciError::Malformed(format!(
                        "version answer has command id 0x{rid:02x}"
                    )));
                }
                let api = body.i32()?;
                let sumo = body.str()?.to_owned();
                Response::Version { api, sumo }
            }
            Command::Get { domain, var, .. } => {
                let (rid, mut body) = r.command()?;
                if rid != expected.wrapping_add(id::RESPONSE_OFFSET) {
                    return Err(TraciError::Malformed(format!(
                        "answer to 0x{expected:02x} has id 0x{rid:02x}"
                    )));
                }
                let v = body.u8()?;
                if v != var.byte() {
                    return Err(TraciError::Malformed(format!(
                        "answer for variable 0x{v:02x}, expected 0x{:02x}",
                        var.byte()
                    )));
                }
                let object = body.str()?.to_owned();
                Response::Value {
                    domain: *domain,
                    var: *var,
                    object,
                    value: body.value()?,
                }
            }
            Command::Subscribe { domain, .. } => {
                let s = r.subscription()?;
                if s.domain != *domain {
                    return Err(TraciError::Malformed(format!(
                        "answer to a {domain:?} subscription is of domain {:?}",
                        s.domain
                    )));
                }
                Response::Subscribed(s)
            }
            Command::SimulationStep { .. } => {
                let n = r.i32()?;
                let n = usize::try_from(n).map_err(|_| {
                    TraciError::Malformed(format!("negative subscription count {n}"))
                })?;
                // No capacity from the count: it is not trusted. Each
                // answer fails on its own when the bytes run out.
                let mut subs = Vec::new();
                for _ in 0..n {
                    subs.push(r.subscription()?);
                }
                Response::Step(subs)
            }
        })
    }
}

impl Value {
    /// The number in a value, as f64 (ints, doubles, bytes).
    pub(crate) fn as_f64(&self) -> Result<f64, TraciError> {
        match self {
            Value::Int(x) => Ok(f64::from(*x)),
            Value::Double(x) => Ok(*x),
            Value::UByte(x) => Ok(f64::from(*x)),
            Value::Byte(x) => Ok(f64::from(*x)),
            other => Err(TraciError::Malformed(format!(
                "expected a number, got {other:?}"
            ))),
        }
    }
}

/// The peek a message reader needs: whether the next bytes hold the
/// status of a simulation step.
pub(crate) fn next_is_step_status(r: &Reader<'_>) -> bool {
    r.next_is(id::SIM_STEP)
}

#[cfg(test)]
mod tests;
