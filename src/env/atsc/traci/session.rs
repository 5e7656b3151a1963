//! A TraCI session over any byte stream (`Read + Write`): the TCP
//! connection to SUMO is one instance ([`Client`]), an in-memory fake SUMO
//! in the tests another. It queues commands, sends them as one message
//! with the next exchange, and checks every answer with the codec.

use std::collections::HashMap;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::Duration;

use super::codec::{
    Command, Domain, Reader, Response, SUBSCRIBE_BEGIN, SUBSCRIBE_END, SubscriptionResult, TlSet,
    Value, Var, next_is_step_status,
};
use super::{API_VERSION, TraciError};

/// Largest message we accept from SUMO (a guard against a garbage length).
pub(crate) const MAX_MESSAGE: usize = 64 << 20;

/// SUMO's default step length [s] (the environment does not change it).
const STEP_LENGTH: f64 = 1.0;

/// Values of one variable subscription domain: `ids x vars` numbers,
/// refreshed by every simulation step.
#[derive(Debug, Clone)]
pub struct Subscription {
    domain: Domain,
    vars: Vec<Var>,
    ids: Vec<String>,
    index: HashMap<String, usize>,
    /// Row-major: `values[obj * vars.len() + k]` (NaN for string values).
    values: Vec<f64>,
    /// String values, same layout (empty for numbers).
    texts: Vec<String>,
}

impl Subscription {
    fn new(domain: Domain, ids: Vec<String>, vars: Vec<Var>) -> Self {
        let index = ids
            .iter()
            .enumerate()
            .map(|(i, s)| (s.clone(), i))
            .collect();
        let values = vec![0.0; ids.len() * vars.len()];
        let texts = vec![String::new(); ids.len() * vars.len()];
        Self {
            domain,
            vars,
            ids,
            index,
            values,
            texts,
        }
    }
    /// Objects subscribed.
    pub fn len(&self) -> usize {
        self.ids.len()
    }
    /// Whether no object is subscribed.
    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }
    /// Value of variable number `k` (in subscription order) of object `obj`.
    pub fn get(&self, obj: usize, k: usize) -> f64 {
        self.values[obj * self.vars.len() + k]
    }
    /// String value of variable number `k` of object `obj`.
    pub fn text(&self, obj: usize, k: usize) -> &str {
        &self.texts[obj * self.vars.len() + k]
    }

    /// Store one object's answer.
    fn apply(&mut self, res: SubscriptionResult) -> Result<(), TraciError> {
        let obj = res.object;
        let Some(&o) = self.index.get(&obj) else {
            return Err(TraciError::Malformed(format!(
                "subscription response for unknown object `{obj}`"
            )));
        };
        if res.values.len() != self.vars.len() {
            return Err(TraciError::Malformed(format!(
                "subscription response for `{obj}` has {} variables, expected {}",
                res.values.len(),
                self.vars.len()
            )));
        }
        let nv = self.vars.len();
        for (k, (v, value)) in res.values.into_iter().enumerate() {
            if v != self.vars[k] {
                return Err(TraciError::Malformed(format!(
                    "subscription response for `{obj}`: variable {v:?}, expected {:?}",
                    self.vars[k]
                )));
            }
            let value = value.map_err(|msg| TraciError::Status {
                cmd: self.domain.subscribe_id(),
                kind: "a subscription error",
                message: format!("`{obj}` variable 0x{:02x}: {msg}", v.byte()),
            })?;
            let at = o * nv + k;
            if let Value::String(t) = value {
                self.texts[at] = t;
                self.values[at] = f64::NAN;
            } else {
                self.values[at] = value.as_f64()?;
            }
        }
        Ok(())
    }
}

/// Apply one subscription answer to the first subscription of its domain.
fn apply(subs: &mut [Subscription], res: SubscriptionResult) -> Result<(), TraciError> {
    match subs.iter_mut().find(|s| s.domain == res.domain) {
        Some(s) => s.apply(res),
        None => Err(TraciError::Malformed(format!(
            "subscription response of domain {:?} for `{}` matches no subscription",
            res.domain, res.object
        ))),
    }
}

/// A refusal (status not OK) as an error; other answers pass.
fn accepted(r: Response) -> Result<Response, TraciError> {
    if let Response::Status(s) = &r {
        s.check()?;
    }
    Ok(r)
}

/// Handle of a subscription inside a [`Session`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SubId(usize);

/// A TraCI session. Set commands are queued ([`Session::set_phase`] and
/// the like) and sent together with the next exchange, usually the
/// [`Session::step`], in one message.
pub struct Session<S> {
    stream: S,
    /// The stream's read limit, named in timeout errors.
    timeout: Duration,
    /// The message being built (its length prefix is filled in on send).
    out: Vec<u8>,
    /// The commands in `out`, in order: each gets an answer.
    queued: Vec<Command>,
    /// An encoding error of a queued command, reported by the next
    /// exchange (queueing itself cannot fail).
    deferred: Option<TraciError>,
    inbuf: Vec<u8>,
    subs: Vec<Subscription>,
    /// Simulation time after the last step [s].
    time: f64,
}

/// The session with SUMO over its TCP connection.
pub type Client = Session<TcpStream>;

impl Session<TcpStream> {
    /// Wrap a connected socket; every read and write waits at most
    /// `timeout`.
    pub fn tcp(stream: TcpStream, timeout: Duration) -> Result<Self, TraciError> {
        stream.set_read_timeout(Some(timeout))?;
        stream.set_write_timeout(Some(timeout))?;
        stream.set_nodelay(true)?;
        Ok(Self::new(stream, timeout))
    }
}

impl<S: Read + Write> Session<S> {
    /// A session over `stream`, whose reads the caller has limited to
    /// `timeout` (a read that times out is reported as such).
    pub fn new(stream: S, timeout: Duration) -> Self {
        Self {
            stream,
            timeout,
            out: Vec::with_capacity(8192),
            queued: Vec::with_capacity(128),
            deferred: None,
            inbuf: Vec::with_capacity(1 << 16),
            subs: Vec::new(),
            time: 0.0,
        }
    }

    fn queue(&mut self, c: Command) {
        if self.out.is_empty() {
            self.out.extend_from_slice(&[0; 4]);
        }
        if let Err(e) = c.encode(&mut self.out) {
            self.deferred.get_or_insert(e);
        }
        self.queued.push(c);
    }

    /// Send the queued commands as one message and read the answer into
    /// `self.inbuf`; returns the commands sent (the answer's order).
    fn exchange(&mut self) -> Result<Vec<Command>, TraciError> {
        let sent = std::mem::take(&mut self.queued);
        if let Some(e) = self.deferred.take() {
            self.out.clear();
            return Err(e);
        }
        let n = u32::try_from(self.out.len()).map_err(|_| TraciError::MessageLength {
            len: self.out.len(),
        })?;
        self.out[..4].copy_from_slice(&n.to_be_bytes());
        let written = self
            .stream
            .write_all(&self.out)
            .and_then(|()| self.stream.flush());
        self.out.clear();
        written.map_err(|e| self.io_err(e))?;
        let mut len = [0u8; 4];
        self.stream
            .read_exact(&mut len)
            .map_err(|e| self.io_err(e))?;
        let total = u32::from_be_bytes(len) as usize;
        if !(4..=MAX_MESSAGE).contains(&total) {
            return Err(TraciError::MessageLength { len: total });
        }
        self.inbuf.resize(total - 4, 0);
        self.stream
            .read_exact(&mut self.inbuf)
            .map_err(|e| self.io_err(e))?;
        Ok(sent)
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

    /// Exchange, check the answers of the commands before the last one,
    /// and return the last one's answer (refusals are errors).
    fn request(&mut self, c: Command) -> Result<Response, TraciError> {
        self.queue(c);
        let sent = self.exchange()?;
        let mut r = Reader::new(&self.inbuf);
        let Some((last, before)) = sent.split_last() else {
            return Err(TraciError::Malformed("no command was queued".into()));
        };
        for c in before {
            accepted(Response::read(&mut r, c)?)?;
        }
        accepted(Response::read(&mut r, last)?)
    }

    /// Ask for the API version and check it is [`API_VERSION`]; returns
    /// SUMO's version text.
    pub fn check_version(&mut self) -> Result<String, TraciError> {
        match self.request(Command::GetVersion)? {
            Response::Version { api, sumo } if api == API_VERSION => Ok(sumo),
            Response::Version { api, sumo } => Err(TraciError::Version {
                got: api,
                version: sumo,
            }),
            other => Err(TraciError::Malformed(format!(
                "getVersion answered by {other:?}"
            ))),
        }
    }

    /// A get command's value.
    fn get(&mut self, domain: Domain, var: Var, object: &str) -> Result<Value, TraciError> {
        let c = Command::Get {
            domain,
            var,
            object: object.to_owned(),
        };
        match self.request(c)? {
            Response::Value { value, .. } => Ok(value),
            other => Err(TraciError::Malformed(format!(
                "a get of {var:?} answered by {other:?}"
            ))),
        }
    }

    fn get_string_list(
        &mut self,
        domain: Domain,
        var: Var,
        object: &str,
    ) -> Result<Vec<String>, TraciError> {
        match self.get(domain, var, object)? {
            Value::StringList(l) => Ok(l),
            other => Err(TraciError::Malformed(format!(
                "expected a string list, got {other:?}"
            ))),
        }
    }

    /// `trafficlight.getRedYellowGreenState(tls)`.
    pub fn tl_state(&mut self, tls: &str) -> Result<String, TraciError> {
        match self.get(Domain::TrafficLight, Var::TlState, tls)? {
            Value::String(s) => Ok(s),
            other => Err(TraciError::Malformed(format!(
                "expected a string, got {other:?}"
            ))),
        }
    }

    /// `trafficlight.getControlledLanes(tls)`: the lane of each signal link.
    pub fn controlled_lanes(&mut self, tls: &str) -> Result<Vec<String>, TraciError> {
        self.get_string_list(Domain::TrafficLight, Var::TlControlledLanes, tls)
    }

    /// The ids of a domain's objects, e.g. all lanes.
    pub fn id_list(&mut self, domain: Domain) -> Result<Vec<String>, TraciError> {
        self.get_string_list(domain, Var::IdList, "")
    }

    /// Subscribe `vars` of every object in `ids` (one message); the current
    /// values are read from the answers at once, later ones from each step.
    pub fn subscribe(
        &mut self,
        domain: Domain,
        ids: Vec<String>,
        vars: Vec<Var>,
    ) -> Result<SubId, TraciError> {
        if vars.is_empty() || vars.len() > 255 {
            return Err(TraciError::Malformed(format!(
                "a subscription of {} variables: allowed 1..=255",
                vars.len()
            )));
        }
        for id in &ids {
            self.queue(Command::Subscribe {
                domain,
                begin: SUBSCRIBE_BEGIN,
                end: SUBSCRIBE_END,
                object: id.clone(),
                vars: vars.clone(),
            });
        }
        let mut sub = Subscription::new(domain, ids, vars);
        if !sub.ids.is_empty() {
            let sent = self.exchange()?;
            let mut r = Reader::new(&self.inbuf);
            for c in &sent {
                if let Response::Subscribed(res) = accepted(Response::read(&mut r, c)?)? {
                    sub.apply(res)?;
                }
            }
        }
        self.subs.push(sub);
        Ok(SubId(self.subs.len() - 1))
    }

    /// The values of a subscription (as of the last step).
    pub fn subscription(&self, id: SubId) -> &Subscription {
        &self.subs[id.0]
    }

    /// Queue `trafficlight.setRedYellowGreenState(tls, state)`.
    pub fn set_tl_state(&mut self, tls: &str, state: &str) {
        self.queue(Command::SetTl {
            tls: tls.to_owned(),
            set: TlSet::State(state.to_owned()),
        });
    }

    /// Queue `trafficlight.setPhase(tls, index)`: the running program
    /// jumps to its phase `index`, which starts now.
    pub fn set_phase(&mut self, tls: &str, index: i32) {
        self.queue(Command::SetTl {
            tls: tls.to_owned(),
            set: TlSet::Phase(index),
        });
    }

    /// Queue `trafficlight.setPhaseDuration(tls, seconds)`.
    pub fn set_phase_duration(&mut self, tls: &str, seconds: f64) {
        self.queue(Command::SetTl {
            tls: tls.to_owned(),
            set: TlSet::PhaseDuration(seconds),
        });
    }

    /// `gui.screenshot(view, file, -1, -1)` (sumo-gui only), sent at once
    /// with any queued commands: sumo-gui saves the view, at its window's
    /// size, to `file` once it has drawn the next simulation step.
    pub fn screenshot(&mut self, view: &str, file: &str) -> Result<(), TraciError> {
        self.request(Command::Screenshot {
            view: view.to_owned(),
            file: file.to_owned(),
            width: -1,
            height: -1,
        })
        .map(|_| ())
    }

    /// Send the queued commands and `simulationStep(target)` (simulate up
    /// to `target` seconds) in one message; refreshes the subscriptions
    /// from the answer.
    ///
    /// Queued commands may only travel with a step of one simulation step
    /// ([`STEP_LENGTH`]): when the target lies further ahead, SUMO 1.15
    /// discards their status answers at the intermediate steps (its server
    /// resets the pending output after each step in which the client is
    /// not due), so the answer could not be checked. Such a step is
    /// refused, and the commands stay queued; send them with a one-step
    /// target first.
    pub fn step(&mut self, target: f64) -> Result<(), TraciError> {
        if !self.queued.is_empty() && target > self.time + STEP_LENGTH + 1e-9 {
            return Err(TraciError::Malformed(format!(
                "commands must be sent with a one-step simulationStep (now {} s, target {target} s)",
                self.time
            )));
        }
        self.step_inner(target, false)
    }

    /// Like [`Session::step`], but the target may lie several simulation
    /// steps ahead of queued commands. SUMO 1.15 then drops the commands'
    /// status answers (they are checked when present): the caller must
    /// confirm their effect otherwise, e.g. through a subscription of the
    /// state it set. Saves a round trip per multi-second step.
    pub fn step_unconfirmed(&mut self, target: f64) -> Result<(), TraciError> {
        let may_drop = target > self.time + STEP_LENGTH + 1e-9;
        self.step_inner(target, may_drop)
    }

    fn step_inner(&mut self, target: f64, may_drop: bool) -> Result<(), TraciError> {
        self.queue(Command::SimulationStep { target });
        let sent = self.exchange()?;
        let mut r = Reader::new(&self.inbuf);
        let Some((last, before)) = sent.split_last() else {
            return Err(TraciError::Malformed("no command was queued".into()));
        };
        for c in before {
            // The step's own status next: the others were dropped.
            if may_drop && next_is_step_status(&r) {
                break;
            }
            accepted(Response::read(&mut r, c)?)?;
        }
        match accepted(Response::read(&mut r, last)?)? {
            Response::Step(results) => {
                for res in results {
                    apply(&mut self.subs, res)?;
                }
            }
            other => {
                return Err(TraciError::Malformed(format!(
                    "simulationStep answered by {other:?}"
                )));
            }
        }
        self.time = self.time.max(target);
        Ok(())
    }

    /// Send `close` (dropping any queued command) and wait for its status
    /// (SUMO then ends).
    pub fn close(&mut self) -> Result<(), TraciError> {
        self.out.clear();
        self.queued.clear();
        self.deferred = None;
        self.request(Command::Close).map(|_| ())
    }
}

#[cfg(test)]
mod tests;
