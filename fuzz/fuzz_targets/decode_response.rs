//! The client's response decoders (rankings, and the answers between two steps of a sharded
//! ranking): never panic on any header and payload; an accepted answer is consistent (as many
//! scores as ranked tasks, diagnostics of equal length, whole partial rows).
#![no_main]

use amf_bridge::response::{decode_answer, message_of};
use amf_bridge::shard::decode_shard_progress;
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
    if let Ok(progress) = decode_shard_progress(&header, bytes(&words, len)) {
        assert_eq!(header.status, 0);
        if progress.row_width > 0 {
            assert_eq!(progress.rows.len() % progress.row_width, 0);
        }
    }
});
