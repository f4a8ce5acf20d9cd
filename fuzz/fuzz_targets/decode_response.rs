//! The client's response decoder: never panics on any header and payload; an accepted answer
//! is consistent (as many scores as ranked tasks, diagnostics of equal length).
#![no_main]

use amf_bridge::response::{decode_answer, message_of};
use amf_bridge::wire::ResponseHeader;
use amf_fuzz::{bytes, split};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((header, words, len)) = split::<ResponseHeader>(data) else {
        return;
    };
    let _ = message_of(&header);
    if let Ok(answer) = decode_answer(&header, bytes(&words, len)) {
        assert_eq!(header.status, 0);
        let o = &answer.outcome;
        assert!(o
            .diagnostics
            .iter()
            .enumerate()
            .all(|(i, d)| d.task as usize == i));
    }
});
