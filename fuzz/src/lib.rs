//! Shared by the fuzz targets: how fuzz bytes become a header and an 8-byte aligned payload
//! (as in shared memory), and the invariants every accepted request must satisfy.
//!
//! Input format of every target: the header's bytes (`size_of::<H>()` of them, little endian,
//! exactly as the `#[repr(C)]` struct lies in memory) followed by the payload bytes. The seed
//! corpus in `corpus/` is real encoded requests and responses in this format (written by the
//! `fuzz_corpus` test of the amf-selector crate).

use amf_bridge::view::MatrixView;

/// Splits `data` into a header of type `H` and a payload copied into `u64` words (8-byte
/// aligned, zero padded); `None` when `data` is shorter than a header.
pub fn split<H: bytemuck::Pod>(data: &[u8]) -> Option<(H, Vec<u64>, usize)> {
    let size = std::mem::size_of::<H>();
    if data.len() < size {
        return None;
    }
    let header: H = bytemuck::pod_read_unaligned(&data[..size]);
    let rest = &data[size..];
    let mut words = vec![0u64; rest.len().div_ceil(8)];
    bytemuck::cast_slice_mut::<u64, u8>(&mut words)[..rest.len()].copy_from_slice(rest);
    Some((header, words, rest.len()))
}

/// The payload bytes of `words` (the first `len` of them: what a loan of that size exposes).
pub fn bytes(words: &[u64], len: usize) -> &[u8] {
    &bytemuck::cast_slice(words)[..len]
}

/// A matrix view is consistent and finite.
pub fn check_matrix(m: &MatrixView<'_, f32>, payload: &[u8]) {
    assert_eq!(m.data.len(), m.rows * m.cols);
    assert!(m.data.iter().all(|v| v.is_finite()));
    within(m.data, payload);
}

/// `slice` lies inside `payload`.
pub fn within<T>(slice: &[T], payload: &[u8]) {
    if slice.is_empty() {
        return;
    }
    let start = slice.as_ptr() as usize;
    let end = start + std::mem::size_of_val(slice);
    let p = payload.as_ptr() as usize;
    assert!(
        start >= p && end <= p + payload.len(),
        "a view escapes the payload"
    );
}

/// Ids in `0..n`.
pub fn ids_below(ids: &[u32], n: usize) {
    assert!(ids.iter().all(|&i| (i as usize) < n));
}

/// `ids` enumerate `0..n` in order, each at least once.
pub fn contiguous(ids: &[u32], n: usize) {
    let mut next = 0usize;
    for &i in ids {
        let i = i as usize;
        assert!(i == next || i + 1 == next, "not contiguous");
        next = i + 1;
    }
    assert_eq!(next, n, "groups without members");
}
