//! Fuzz the wire decoder (docs/model.md section 6 message format): arbitrary bytes
//! must decode to a typed error or to a message that re-encodes and decodes
//! to itself, in every coding; `peek` must agree with `decode`.
#![no_main]

use libfuzzer_sys::fuzz_target;
use macacc::comm::wire::{self, Coding};

fuzz_target!(|data: &[u8]| {
    let peeked = wire::peek(data);
    if let Ok(msg) = wire::decode(data) {
        let header = peeked.expect("peek must accept what decode accepts");
        assert_eq!(header.parameters, msg.parameters());
        assert_eq!(header.tensors, msg.tensors.len());
        for coding in [Coding::RunLength, Coding::FixedWidth] {
            let bytes = wire::encode(&msg, coding).expect("decoded messages are encodable");
            assert_eq!(wire::decode(&bytes).as_ref(), Ok(&msg));
        }
    }
});
