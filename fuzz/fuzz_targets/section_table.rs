//! The section-table parser on its own, for requests and responses: never panics, and every
//! section it accepts is aligned, inside `payload_bytes`, sized by its shape and disjoint from
//! the others.
#![no_main]

use amf_bridge::decode::is_request_field;
use amf_bridge::response::is_response_field;
use amf_bridge::sections::SectionTable;
use amf_bridge::wire::{FieldId, RequestHeader, SECTION_ALIGN};
use amf_fuzz::{bytes, split};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((h, words, len)) = split::<RequestHeader>(data) else {
        return;
    };
    let payload = bytes(&words, len);
    let filters: [fn(FieldId) -> bool; 3] = [is_request_field, is_response_field, |_| true];
    for allowed in filters {
        let Ok(table) =
            SectionTable::parse(&h.sections, h.n_sections, payload, h.payload_bytes, allowed)
        else {
            continue;
        };
        assert!(h.payload_bytes as usize <= payload.len());
        let mut spans = Vec::new();
        for &field in FieldId::ALL {
            let Some(s) = table.get(field) else { continue };
            assert!(allowed(field));
            let start = s.bytes.as_ptr() as usize - payload.as_ptr() as usize;
            assert_eq!(start as u64 % SECTION_ALIGN, 0);
            assert!(start + s.bytes.len() <= h.payload_bytes as usize);
            let elements: u64 = s.shape.iter().product();
            assert_eq!(elements * s.dtype.size(), s.bytes.len() as u64);
            if !s.bytes.is_empty() {
                spans.push((start, start + s.bytes.len()));
            }
        }
        spans.sort_unstable();
        assert!(
            spans.windows(2).all(|w| w[0].1 <= w[1].0),
            "overlapping sections"
        );
    }
});
