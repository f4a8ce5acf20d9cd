//! Page-locking the request's shared memory for fast host-to-device copies.
//!
//! A copy from ordinary (pageable) memory goes through the driver's staging buffers at a
//! fraction of the link's speed and blocks the host thread; a copy from registered memory is a
//! direct, asynchronous DMA. Registration costs far more than one copy (the pages are pinned
//! one by one), so each stretch of the requests' shared memory is registered once and reused
//! by every later request that lands in it: iceoryx2 hands out loans from a fixed segment per
//! client, so the same few ranges come back request after request.
//!
//! A registration is tied to the mapping it was made for. Before each use the registry checks
//! the process's mappings (`/proc/self/maps`): a range whose mapping is gone or was replaced
//! (a client that disconnected, and a new segment at the same address) is unregistered first,
//! because the driver would otherwise keep copying from the old pages.

use std::ops::Range;

use cudarc::driver::sys;

/// Payloads below this size are copied without registering (registration would not pay).
pub const MIN_REGISTER_BYTES: usize = 4 << 20;

/// One mapping of `/proc/self/maps`: its address range and identity.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Mapping {
    range: Range<usize>,
    /// (offset, device, inode, path): what makes it the same mapping later.
    identity: String,
}

impl Mapping {
    /// Whether a file backs the mapping (an inode other than 0): only then does its identity
    /// change when the mapping is replaced.
    fn is_file(&self) -> bool {
        self.identity
            .split_whitespace()
            .nth(2)
            .is_some_and(|inode| inode != "0")
    }
}

/// A registered range and the mapping it lies in.
#[derive(Debug, Clone)]
struct Registered {
    range: Range<usize>,
    mapping: Mapping,
}

/// The host ranges registered with the driver, with the mappings they belong to.
#[derive(Debug, Default)]
pub struct Registry {
    ranges: Vec<Registered>,
    /// Set after a registration failed (e.g. the driver refuses this kind of mapping): later
    /// requests copy from pageable memory without trying again.
    disabled: bool,
    /// Segments registered with CUDA so far (for logs and tests).
    pub registrations: u64,
    /// Requests that found their segment already registered (for logs and tests).
    pub reuses: u64,
}

fn page_size() -> usize {
    4096
}

/// Parses one line of `/proc/self/maps`.
fn parse_mapping(line: &str) -> Option<Mapping> {
    let mut fields = line.split_whitespace();
    let (start, end) = fields.next()?.split_once('-')?;
    let range = usize::from_str_radix(start, 16).ok()?..usize::from_str_radix(end, 16).ok()?;
    let _perms = fields.next()?;
    let identity: Vec<&str> = fields.collect();
    Some(Mapping {
        range,
        identity: identity.join(" "),
    })
}

fn mappings() -> Vec<Mapping> {
    std::fs::read_to_string("/proc/self/maps")
        .map(|text| text.lines().filter_map(parse_mapping).collect())
        .unwrap_or_default()
}

/// The mapping that contains all of `range`.
fn mapping_of<'m>(maps: &'m [Mapping], range: &Range<usize>) -> Option<&'m Mapping> {
    maps.iter()
        .find(|m| m.range.start <= range.start && range.end <= m.range.end)
}

impl Registry {
    /// Makes sure the pages of `bytes` are registered (page-aligned, within their mapping).
    /// Failures are logged, never returned: the copies then run from pageable memory.
    pub fn register(&mut self, bytes: &[u8], file_backed: bool) {
        if self.disabled || bytes.len() < MIN_REGISTER_BYTES {
            return;
        }
        let maps = mappings();
        self.forget_stale(&maps);
        let start = bytes.as_ptr() as usize / page_size() * page_size();
        let end = (bytes.as_ptr() as usize + bytes.len()).next_multiple_of(page_size());
        let Some(mapping) = mapping_of(&maps, &(start..end)).cloned() else {
            tracing::debug!("payload is not inside one mapping; copies stay pageable");
            return;
        };
        if file_backed && !mapping.is_file() {
            tracing::debug!("payload is not in a file mapping; copies stay pageable");
            return;
        }
        if self
            .ranges
            .iter()
            .any(|r| r.range.start <= start && end <= r.range.end)
        {
            self.reuses += 1;
            return;
        }
        // Registered ranges may not overlap: merge every registered range the new one touches
        // (they are all inside the same mapping, so the hull has no unmapped gap).
        let mut hull = start..end;
        let mut keep = Vec::with_capacity(self.ranges.len());
        for r in std::mem::take(&mut self.ranges) {
            let overlaps = r.range.start < hull.end && hull.start < r.range.end;
            if overlaps && r.mapping == mapping {
                hull = hull.start.min(r.range.start)..hull.end.max(r.range.end);
                unregister(&r.range);
            } else {
                keep.push(r);
            }
        }
        self.ranges = keep;
        // SAFETY: `hull` is page-aligned and lies inside one live mapping of this process
        // (checked against /proc/self/maps just now); READ_ONLY matches the selector's view of
        // request memory, which it never writes. The registration is undone by `unregister`
        // before the mapping can be reused (`forget_stale`).
        let status = unsafe {
            sys::cuMemHostRegister_v2(
                hull.start as *mut std::ffi::c_void,
                hull.end - hull.start,
                sys::CU_MEMHOSTREGISTER_READ_ONLY,
            )
        };
        match status.result() {
            Ok(()) => {
                self.registrations += 1;
                tracing::debug!(
                    bytes = hull.end - hull.start,
                    "registered request memory with CUDA"
                );
                self.ranges.push(Registered {
                    range: hull,
                    mapping,
                });
            }
            Err(e) => {
                tracing::warn!(error = ?e, "cuMemHostRegister failed; request copies stay pageable");
                self.disabled = true;
            }
        }
    }

    /// Unregisters ranges whose mapping is gone or changed.
    fn forget_stale(&mut self, maps: &[Mapping]) {
        self.ranges.retain(|r| {
            let alive = mapping_of(maps, &r.range).is_some_and(|m| *m == r.mapping);
            if !alive {
                unregister(&r.range);
            }
            alive
        });
    }

    /// Bytes registered now.
    pub fn registered_bytes(&self) -> usize {
        self.ranges.iter().map(|r| r.range.len()).sum()
    }

    /// Unregisters everything (for memory the caller is about to free).
    pub fn clear(&mut self) {
        for r in std::mem::take(&mut self.ranges) {
            unregister(&r.range);
        }
    }
}

fn unregister(range: &Range<usize>) {
    // SAFETY: `range.start` is the base address of an earlier successful registration; the
    // driver looks it up in its own table (an address it does not know is an error code, not
    // undefined behaviour).
    let status = unsafe { sys::cuMemHostUnregister(range.start as *mut std::ffi::c_void) };
    if let Err(e) = status.result() {
        tracing::debug!(error = ?e, "cuMemHostUnregister");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn maps_lines_parse() {
        let m = parse_mapping(
            "7f0000000000-7f0000400000 r--s 00000000 00:1a 12345  /dev/shm/iox2_abc.data",
        )
        .unwrap();
        assert_eq!(m.range, 0x7f00_0000_0000..0x7f00_0040_0000);
        assert_eq!(m.identity, "00000000 00:1a 12345 /dev/shm/iox2_abc.data");
        assert!(m.is_file());
        let anon = parse_mapping("7f0000000000-7f0000400000 rw-p 00000000 00:00 0").unwrap();
        assert!(!anon.is_file());
        let maps = vec![m];
        assert!(mapping_of(&maps, &(0x7f00_0000_1000..0x7f00_0000_2000)).is_some());
        assert!(mapping_of(&maps, &(0x7f00_003f_f000..0x7f00_0040_1000)).is_none());
        assert!(parse_mapping("garbage").is_none());
    }

    #[test]
    fn this_process_has_mappings() {
        let maps = mappings();
        let here = maps_lines_parse as fn() as usize;
        assert!(maps.iter().any(|m| m.range.contains(&here)));
    }
}
