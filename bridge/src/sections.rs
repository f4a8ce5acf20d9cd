//! Reading and writing a section table: named, typed, 64-byte aligned arrays in one payload.
//!
//! [`SectionWriter`] lays arrays out back to back (each at the next multiple of
//! [`SECTION_ALIGN`]) and records their entries; [`SectionTable`] checks a received table against
//! its payload (bounds, alignment, overlap, duplicates, dtype sizes) before anything reads it.

use crate::error::{fail, WireError};
use crate::wire::{DType, ErrorCode, FieldId, SectionEntry, MAX_NDIM, MAX_SECTIONS, SECTION_ALIGN};

/// Builds a payload of `u64` words and its section entries.
#[derive(Debug, Default)]
pub struct SectionWriter {
    bytes: Vec<u8>,
    entries: Vec<SectionEntry>,
}

impl SectionWriter {
    /// An empty payload.
    pub fn new() -> Self {
        Self::default()
    }

    /// Appends an array of `dtype` elements with `shape`, given as raw little-endian bytes.
    pub fn push_bytes(&mut self, field: FieldId, dtype: DType, shape: &[usize], data: &[u8]) {
        assert!(shape.len() <= MAX_NDIM, "at most {MAX_NDIM} dimensions");
        assert!(
            self.entries.len() < MAX_SECTIONS,
            "at most {MAX_SECTIONS} sections"
        );
        let offset = align_up(self.bytes.len() as u64, SECTION_ALIGN);
        self.bytes.resize(offset as usize, 0);
        self.bytes.extend_from_slice(data);
        let mut dims = [0u64; MAX_NDIM];
        for (d, &s) in dims.iter_mut().zip(shape) {
            *d = s as u64;
        }
        self.entries.push(SectionEntry {
            field: field.code(),
            dtype: dtype.code(),
            ndim: shape.len() as u32,
            reserved: 0,
            shape: dims,
            offset,
            nbytes: data.len() as u64,
        });
    }

    /// Appends an `f32` array with `shape`.
    pub fn push_f32(&mut self, field: FieldId, shape: &[usize], data: &[f32]) {
        self.push_bytes(field, DType::F32, shape, bytemuck::cast_slice(data));
    }

    /// Appends a `u32` array with `shape`.
    pub fn push_u32(&mut self, field: FieldId, shape: &[usize], data: &[u32]) {
        self.push_bytes(field, DType::U32, shape, bytemuck::cast_slice(data));
    }

    /// Appends an `f64` array with `shape`.
    pub fn push_f64(&mut self, field: FieldId, shape: &[usize], data: &[f64]) {
        self.push_bytes(field, DType::F64, shape, bytemuck::cast_slice(data));
    }

    /// Bytes used so far (the `payload_bytes` of a header).
    pub fn payload_bytes(&self) -> u64 {
        self.bytes.len() as u64
    }

    /// The payload as `u64` words (zero padded) and the section table, padded to
    /// [`MAX_SECTIONS`] entries, with the number of used entries.
    pub fn finish(self) -> (Vec<u64>, [SectionEntry; MAX_SECTIONS], u32) {
        let words = self.bytes.len().div_ceil(8).max(1);
        let mut payload = vec![0u64; words];
        bytemuck::cast_slice_mut::<u64, u8>(&mut payload)[..self.bytes.len()]
            .copy_from_slice(&self.bytes);
        let mut table = [SectionEntry::zeroed(); MAX_SECTIONS];
        table[..self.entries.len()].copy_from_slice(&self.entries);
        (payload, table, self.entries.len() as u32)
    }
}

impl SectionEntry {
    /// An unused table entry.
    pub const fn zeroed() -> Self {
        Self {
            field: 0,
            dtype: 0,
            ndim: 0,
            reserved: 0,
            shape: [0; MAX_NDIM],
            offset: 0,
            nbytes: 0,
        }
    }
}

pub(crate) fn align_up(x: u64, align: u64) -> u64 {
    x.div_ceil(align) * align
}

/// One checked section: its field, dtype, shape and bytes.
#[derive(Debug, Clone, Copy)]
pub struct Section<'a> {
    /// The field it holds.
    pub field: FieldId,
    /// Its element type.
    pub dtype: DType,
    /// Its extents (`ndim` of them).
    pub shape: &'a [u64],
    /// Its bytes in the payload.
    pub bytes: &'a [u8],
}

impl<'a> Section<'a> {
    /// The elements as `T` (alignment was checked with the table).
    fn cast<T: bytemuck::Pod>(&self) -> Result<&'a [T], WireError> {
        bytemuck::try_cast_slice(self.bytes).or_else(|e| {
            fail(
                ErrorCode::BadSection,
                self.field,
                format!("{} cannot be viewed as its dtype: {e}", self.field.name()),
            )
        })
    }

    fn expect(&self, dtype: DType) -> Result<(), WireError> {
        if self.dtype != dtype {
            return fail(
                ErrorCode::BadDtype,
                self.field,
                format!(
                    "{} must be {}, got {}",
                    self.field.name(),
                    dtype.name(),
                    self.dtype.name()
                ),
            );
        }
        Ok(())
    }

    /// The elements as `f32`; `bad_dtype` if the section holds another type.
    pub fn f32(&self) -> Result<&'a [f32], WireError> {
        self.expect(DType::F32)?;
        self.cast()
    }

    /// The elements as `u32`; `bad_dtype` if the section holds another type.
    pub fn u32(&self) -> Result<&'a [u32], WireError> {
        self.expect(DType::U32)?;
        self.cast()
    }

    /// The elements as `f64`; `bad_dtype` if the section holds another type.
    pub fn f64(&self) -> Result<&'a [f64], WireError> {
        self.expect(DType::F64)?;
        self.cast()
    }
}

/// A section table checked against its payload.
#[derive(Debug)]
pub struct SectionTable<'a> {
    sections: Vec<Section<'a>>,
}

impl<'a> SectionTable<'a> {
    /// Checks `entries[..n_sections]` against `payload` (of which the first `payload_bytes` are
    /// valid): known fields and dtypes, no duplicates, `ndim ≤ 3` with unused dimensions 0,
    /// 64-byte aligned offsets, `nbytes` equal to the shape's element count times the dtype size,
    /// every section inside the payload, no two sections overlapping. `allowed` says which fields
    /// may appear in this direction.
    pub fn parse(
        entries: &'a [SectionEntry; MAX_SECTIONS],
        n_sections: u32,
        payload: &'a [u8],
        payload_bytes: u64,
        allowed: impl Fn(FieldId) -> bool,
    ) -> Result<Self, WireError> {
        if n_sections as usize > MAX_SECTIONS {
            return fail(
                ErrorCode::BadSection,
                FieldId::Header,
                format!("n_sections is {n_sections}; the limit is {MAX_SECTIONS}"),
            );
        }
        if payload_bytes > payload.len() as u64 {
            return fail(
                ErrorCode::BadSection,
                FieldId::Payload,
                format!(
                    "header claims payload_bytes = {payload_bytes} but the payload holds {} bytes",
                    payload.len()
                ),
            );
        }
        let mut sections: Vec<Section<'a>> = Vec::with_capacity(n_sections as usize);
        let mut spans: Vec<(u64, u64, FieldId)> = Vec::with_capacity(n_sections as usize);
        for (i, e) in entries[..n_sections as usize].iter().enumerate() {
            let field = FieldId::from_code(e.field)
                .filter(|f| allowed(*f))
                .ok_or_else(|| {
                    WireError::new(
                        ErrorCode::BadSection,
                        FieldId::Header,
                        format!("section {i} has unknown field code {}", e.field),
                    )
                })?;
            let name = field.name();
            if sections.iter().any(|s| s.field == field) {
                return fail(
                    ErrorCode::DuplicateField,
                    field,
                    format!("{name} appears twice in the section table"),
                );
            }
            let dtype = DType::from_code(e.dtype).ok_or_else(|| {
                WireError::new(
                    ErrorCode::BadDtype,
                    field,
                    format!("{name} has unknown dtype code {}", e.dtype),
                )
            })?;
            let ndim = e.ndim as usize;
            if ndim > MAX_NDIM {
                return fail(
                    ErrorCode::BadShape,
                    field,
                    format!("{name} has ndim = {ndim}; the limit is {MAX_NDIM}"),
                );
            }
            if e.shape[ndim..].iter().any(|&s| s != 0) {
                return fail(
                    ErrorCode::BadShape,
                    field,
                    format!("{name} has non-zero extents beyond ndim = {ndim}"),
                );
            }
            if e.offset % SECTION_ALIGN != 0 {
                return fail(
                    ErrorCode::BadSection,
                    field,
                    format!(
                        "{name} starts at byte {}, not a multiple of {SECTION_ALIGN}",
                        e.offset
                    ),
                );
            }
            let expected = e.shape[..ndim]
                .iter()
                .try_fold(dtype.size(), |acc, &s| acc.checked_mul(s))
                .ok_or_else(|| {
                    WireError::new(
                        ErrorCode::BadShape,
                        field,
                        format!("{name}'s shape overflows 64 bits"),
                    )
                })?;
            if e.nbytes != expected {
                return fail(
                    ErrorCode::BadSection,
                    field,
                    format!(
                        "{name} claims {} bytes but its shape {:?} of {} needs {expected}",
                        e.nbytes,
                        &e.shape[..ndim],
                        dtype.name()
                    ),
                );
            }
            let end = e
                .offset
                .checked_add(e.nbytes)
                .filter(|&end| end <= payload_bytes)
                .ok_or_else(|| {
                    WireError::new(
                        ErrorCode::BadSection,
                        field,
                        format!(
                            "{name} spans bytes {}..{} beyond payload_bytes = {payload_bytes}",
                            e.offset,
                            e.offset.saturating_add(e.nbytes)
                        ),
                    )
                })?;
            spans.push((e.offset, end, field));
            sections.push(Section {
                field,
                dtype,
                shape: &e.shape[..ndim],
                bytes: &payload[e.offset as usize..end as usize],
            });
        }
        spans.sort_unstable_by_key(|s| (s.0, s.1));
        for pair in spans.windows(2) {
            let ((_, end_a, a), (start_b, _, b)) = (pair[0], pair[1]);
            if start_b < end_a {
                return fail(
                    ErrorCode::BadSection,
                    b,
                    format!("{} overlaps {} in the payload", b.name(), a.name()),
                );
            }
        }
        Ok(Self { sections })
    }

    /// The section of `field`, if present.
    pub fn get(&self, field: FieldId) -> Option<&Section<'a>> {
        self.sections.iter().find(|s| s.field == field)
    }

    /// The section of `field`, or a `missing_field` error.
    pub fn require(&self, field: FieldId) -> Result<&Section<'a>, WireError> {
        self.get(field).ok_or_else(|| {
            WireError::new(
                ErrorCode::MissingField,
                field,
                format!("{} is required", field.name()),
            )
        })
    }

    /// The section of `field`, or a `missing_field` error that says what it should hold.
    pub fn require_with(&self, field: FieldId, what: &str) -> Result<&Section<'a>, WireError> {
        self.get(field).ok_or_else(|| {
            WireError::new(
                ErrorCode::MissingField,
                field,
                format!("{} is required: {what}", field.name()),
            )
        })
    }
}
