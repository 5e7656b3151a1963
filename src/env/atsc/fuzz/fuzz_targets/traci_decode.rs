//! Fuzz the TraCI decoder: arbitrary bytes must decode to a typed error or
//! to a command / an answer that re-encodes and decodes to itself; it never
//! panics. (Bytes are not compared: the decoder also accepts the long
//! command form for short commands, which the encoder does not write.)
#![no_main]

use libfuzzer_sys::fuzz_target;
use macacc::env::atsc::traci::codec::{Command, Response, TlSet};
use macacc::env::atsc::traci::{Domain, Var};

/// One command of each answer shape the session reads.
fn commands() -> Vec<Command> {
    let get = |domain, var| Command::Get {
        domain,
        var,
        object: "nt1".into(),
    };
    vec![
        Command::GetVersion,
        Command::Close,
        Command::SimulationStep { target: 5.0 },
        Command::SetTl {
            tls: "nt1".into(),
            set: TlSet::Phase(3),
        },
        get(Domain::TrafficLight, Var::TlControlledLanes),
        get(Domain::Lane, Var::IdList),
        get(Domain::TrafficLight, Var::TlState),
        Command::Subscribe {
            domain: Domain::LaneArea,
            begin: 0.0,
            end: 1e9,
            object: "d".into(),
            vars: vec![Var::VehicleNumber, Var::HaltingNumber],
        },
    ]
}

fuzz_target!(|data: &[u8]| {
    if let Ok((c, used)) = Command::decode(data) {
        let mut out = Vec::new();
        c.encode(&mut out).expect("decoded commands are encodable");
        let (again, n) = Command::decode(&out).expect("re-encoded commands decode");
        assert_eq!(n, out.len());
        assert_eq!(format!("{again:?}"), format!("{c:?}"));
        assert!(used <= data.len());
    }
    // The first byte picks the command the bytes answer.
    let Some((&pick, rest)) = data.split_first() else {
        return;
    };
    let cmds = commands();
    let c = &cmds[usize::from(pick) % cmds.len()];
    if let Ok((r, used)) = Response::decode(rest, c) {
        let mut out = Vec::new();
        r.encode(c, &mut out).expect("decoded answers are encodable");
        // OK answers other than a bare status drop the status text: compare
        // the decoded values, not bytes.
        let (again, n) = Response::decode(&out, c).expect("re-encoded answers decode");
        assert_eq!(n, out.len());
        assert_eq!(format!("{again:?}"), format!("{r:?}"));
        assert!(used <= rest.len());
    }
});
