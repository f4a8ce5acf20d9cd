//! The backend's own kernels (`kernels.cu`): compiled once per process by NVRTC for the
//! device's compute capability, launched on the compute stream through the checked wrappers
//! below. Each wrapper checks the extents of the buffers the kernel will touch, from the same
//! sizes it passes to the kernel; that check is what the `unsafe` launches rely on.

use std::sync::Arc;

use cudarc::driver::{
    CudaContext, CudaFunction, CudaSlice, CudaView, CudaViewMut, LaunchConfig, PushKernelArg,
};
use cudarc::nvrtc::{compile_ptx_with_opts, CompileOptions};

use super::{check_extent, Gpu, GpuError};

/// The kernel source, compiled at run time.
pub(crate) const SOURCE: &str = include_str!("kernels.cu");

/// Threads per block of the 1-d kernels (`THREADS` in the source).
const THREADS: u32 = 256;

/// The compiled kernels.
pub(crate) struct Kernels {
    widen_scaled: CudaFunction,
    scaled_identity: CudaFunction,
    mirror_lower: CudaFunction,
    column_quadratic: CudaFunction,
    block_grams: CudaFunction,
    block_factor_solve: CudaFunction,
    panel_gains_f32: CudaFunction,
    panel_gains_f64: CudaFunction,
    subtract_reduction_f32: CudaFunction,
    subtract_reduction_f64: CudaFunction,
}

/// NVRTC's architecture option for a compute capability (`compute_90` for an H100).
fn arch_option(major: i32, minor: i32) -> String {
    format!("--gpu-architecture=compute_{major}{minor}")
}

/// Compiles the source to PTX for `capability` (no GPU needed: NVRTC alone).
pub(crate) fn compile_source(capability: (i32, i32)) -> Result<cudarc::nvrtc::Ptx, GpuError> {
    let opts = CompileOptions {
        options: vec![
            arch_option(capability.0, capability.1),
            "--std=c++17".into(),
        ],
        name: Some("amf_kernels.cu".into()),
        ..Default::default()
    };
    compile_ptx_with_opts(SOURCE, opts).map_err(|e| GpuError::call("nvrtcCompileProgram", e))
}

impl Kernels {
    pub(crate) fn compile(
        ctx: &Arc<CudaContext>,
        capability: (i32, i32),
    ) -> Result<Self, GpuError> {
        let ptx = compile_source(capability)?;
        let module = ctx
            .load_module(ptx)
            .map_err(|e| GpuError::call("cuModuleLoadData", e))?;
        let f = |name: &str| {
            module
                .load_function(name)
                .map_err(|e| GpuError::call("cuModuleGetFunction", format!("{name}: {e:?}")))
        };
        Ok(Self {
            widen_scaled: f("widen_scaled")?,
            scaled_identity: f("scaled_identity")?,
            mirror_lower: f("mirror_lower")?,
            column_quadratic: f("column_quadratic")?,
            block_grams: f("block_grams")?,
            block_factor_solve: f("block_factor_solve")?,
            panel_gains_f32: f("panel_gains_f32")?,
            panel_gains_f64: f("panel_gains_f64")?,
            subtract_reduction_f32: f("subtract_reduction_f32")?,
            subtract_reduction_f64: f("subtract_reduction_f64")?,
        })
    }
}

/// A grid-stride launch over `n` items.
fn grid_stride(n: usize) -> LaunchConfig {
    let blocks = n.div_ceil(THREADS as usize).clamp(1, 65_535) as u32;
    LaunchConfig {
        grid_dim: (blocks, 1, 1),
        block_dim: (THREADS, 1, 1),
        shared_mem_bytes: 0,
    }
}

fn launch_err(name: &'static str) -> impl Fn(cudarc::driver::DriverError) -> GpuError {
    move |e| GpuError::call(name, e)
}

/// Element types of the cross-product matrix E read by the gain kernels.
pub(crate) trait CrossElem: cudarc::driver::DeviceRepr {
    fn gains_kernel(k: &Kernels) -> &CudaFunction;
    fn subtract_kernel(k: &Kernels) -> &CudaFunction;
}

impl CrossElem for f32 {
    fn gains_kernel(k: &Kernels) -> &CudaFunction {
        &k.panel_gains_f32
    }
    fn subtract_kernel(k: &Kernels) -> &CudaFunction {
        &k.subtract_reduction_f32
    }
}

impl CrossElem for f64 {
    fn gains_kernel(k: &Kernels) -> &CudaFunction {
        &k.panel_gains_f64
    }
    fn subtract_kernel(k: &Kernels) -> &CudaFunction {
        &k.subtract_reduction_f64
    }
}

/// The host side of a block table: row starts (K + 1), Gram offsets (K + 1) and the Gram tile
/// list (block, tile row, tile column), built from the blocks' row starts. The checks before
/// each launch read it, so they can be tested without a GPU.
pub(crate) struct BlockLayout {
    pub starts: Vec<i32>,
    pub gram_offsets: Vec<i64>,
    pub tiles: Vec<i32>,
}

impl BlockLayout {
    /// The layout of blocks with row starts `starts` (non-decreasing, K + 1 entries).
    pub(crate) fn new(starts: &[usize]) -> Result<Self, GpuError> {
        let too_big = || GpuError::call("block table", "more than 2^31 candidate rows");
        let starts_i32: Vec<i32> = starts
            .iter()
            .map(|&s| i32::try_from(s).map_err(|_| too_big()))
            .collect::<Result<_, _>>()?;
        let mut gram_offsets = Vec::with_capacity(starts.len());
        let mut tiles = Vec::new();
        let mut offset = 0i64;
        gram_offsets.push(0);
        for (b, w) in starts.windows(2).enumerate() {
            let m = w[1] - w[0];
            offset += (m * m) as i64;
            gram_offsets.push(offset);
            let t = m.div_ceil(GRAM_TILE);
            for ti in 0..t {
                for tj in 0..=ti {
                    tiles.extend([b as i32, ti as i32, tj as i32]);
                }
            }
        }
        Ok(Self {
            starts: starts_i32,
            gram_offsets,
            tiles,
        })
    }

    pub(crate) fn n_blocks(&self) -> usize {
        self.starts.len().saturating_sub(1)
    }

    /// Elements of the packed Gram buffer.
    pub(crate) fn gram_len(&self) -> usize {
        self.gram_offsets.last().map_or(0, |&x| x as usize)
    }

    /// Candidate rows in all.
    pub(crate) fn rows(&self) -> usize {
        self.starts.last().map_or(0, |&x| x as usize)
    }

    pub(crate) fn n_tiles(&self) -> usize {
        self.tiles.len() / 3
    }
}

/// The candidate blocks as the kernels see them: the [`BlockLayout`] and its device copies.
pub(crate) struct BlockTable {
    pub host: BlockLayout,
    pub starts: CudaSlice<i32>,
    pub gram_offsets: CudaSlice<i64>,
    pub tiles: CudaSlice<i32>,
}

impl BlockTable {
    pub(crate) fn n_blocks(&self) -> usize {
        self.host.n_blocks()
    }

    /// Elements of the packed Gram buffer.
    pub(crate) fn gram_len(&self) -> usize {
        self.host.gram_len()
    }
}

/// Checks that the packed Gram buffer holds every block's m² entries. Not a matrix extent
/// (`check_extent`): the kernels index it with the table's 64-bit offsets, so its length is not
/// bound by the libraries' 32-bit sizes.
fn check_gram_buffer(what: &'static str, len: usize, layout: &BlockLayout) -> Result<(), GpuError> {
    let need = layout.gram_len();
    if need <= len {
        Ok(())
    } else {
        Err(GpuError::Call {
            call: what,
            detail: format!("the blocks' Grams need {need} elements, the buffer has {len}"),
        })
    }
}

/// The checks `block_grams` launches after: x and u hold d × rows, the Gram buffer every block's.
fn check_block_grams(
    layout: &BlockLayout,
    (x_len, u_len, grams_len): (usize, usize, usize),
    d: usize,
) -> Result<(), GpuError> {
    let rows = layout.rows();
    check_extent("block_grams x", x_len, 0, d, rows, d.max(1))?;
    check_extent("block_grams u", u_len, 0, d, rows, d.max(1))?;
    check_gram_buffer("block_grams grams", grams_len, layout)
}

/// The checks `block_factor_solve` launches after (lengths of grams, u, own, fail and w).
fn check_block_factor_solve(
    layout: &BlockLayout,
    (grams_len, u_len, own_len, fail_len): (usize, usize, usize, usize),
    w_len: Option<usize>,
    d: usize,
) -> Result<(), GpuError> {
    let (rows, k) = (layout.rows(), layout.n_blocks());
    check_gram_buffer("block_factor_solve grams", grams_len, layout)?;
    check_extent("block_factor_solve u", u_len, 0, d, rows, d.max(1))?;
    check_extent("block_factor_solve own", own_len, 0, k, 1, k)?;
    check_extent("block_factor_solve fail", fail_len, 0, k, 1, k)?;
    if let Some(w_len) = w_len {
        check_extent("block_factor_solve w", w_len, 0, d, rows, d.max(1))?;
    }
    Ok(())
}

/// Tile edge of `block_grams` (`TILE` in the source).
const GRAM_TILE: usize = 32;

impl Gpu {
    /// Uploads the block layout: `starts` (non-decreasing row starts, K + 1 entries).
    pub(crate) fn block_table(&self, starts: &[usize]) -> Result<BlockTable, GpuError> {
        let host = BlockLayout::new(starts)?;
        let upload = |s: &[i32]| {
            self.compute
                .clone_htod(s)
                .map_err(|e| GpuError::call("cuMemcpyHtoD", e))
        };
        let starts = upload(&host.starts)?;
        let tiles = upload(if host.tiles.is_empty() {
            &[0]
        } else {
            &host.tiles
        })?;
        let gram_offsets = self
            .compute
            .clone_htod(&host.gram_offsets)
            .map_err(|e| GpuError::call("cuMemcpyHtoD", e))?;
        Ok(BlockTable {
            host,
            starts,
            gram_offsets,
            tiles,
        })
    }

    /// dst[..n] = scale · src[..n] (f32 → f64).
    pub(crate) fn widen_scaled(
        &self,
        src: &CudaView<'_, f32>,
        dst: &mut CudaViewMut<'_, f64>,
        n: usize,
        scale: f64,
    ) -> Result<(), GpuError> {
        check_extent("widen_scaled src", src.len(), 0, n, 1, n.max(1))?;
        check_extent("widen_scaled dst", dst.len(), 0, n, 1, n.max(1))?;
        if n == 0 {
            return Ok(());
        }
        let n64 = n as i64;
        let mut args = self.compute.launch_builder(&self.kernels.widen_scaled);
        args.arg(src).arg(dst).arg(&n64).arg(&scale);
        // SAFETY: the kernel reads src[0..n] and writes dst[0..n], both checked above.
        unsafe { args.launch(grid_stride(n)) }
            .map(|_| ())
            .map_err(launch_err("widen_scaled"))
    }

    /// a = diag·I (n × n, ld n).
    pub(crate) fn scaled_identity(
        &self,
        a: &mut CudaSlice<f64>,
        n: usize,
        diag: f64,
    ) -> Result<(), GpuError> {
        check_extent("scaled_identity", a.len(), 0, n, n, n.max(1))?;
        if n == 0 {
            return Ok(());
        }
        let n32 = n as i32;
        let mut args = self.compute.launch_builder(&self.kernels.scaled_identity);
        args.arg(a).arg(&n32).arg(&diag);
        // SAFETY: the kernel writes a[0..n²], checked above (n fits an i32 by the check).
        unsafe { args.launch(grid_stride(n * n)) }
            .map(|_| ())
            .map_err(launch_err("scaled_identity"))
    }

    /// Copies the lower triangle of a (n × n, ld n) onto the upper one.
    pub(crate) fn mirror_lower(&self, a: &mut CudaSlice<f64>, n: usize) -> Result<(), GpuError> {
        check_extent("mirror_lower", a.len(), 0, n, n, n.max(1))?;
        if n == 0 {
            return Ok(());
        }
        let n32 = n as i32;
        let mut args = self.compute.launch_builder(&self.kernels.mirror_lower);
        args.arg(a).arg(&n32);
        // SAFETY: the kernel reads and writes a[0..n²], checked above.
        unsafe { args.launch(grid_stride(n * n)) }
            .map(|_| ())
            .map_err(launch_err("mirror_lower"))
    }

    /// out[j] = max(x_jᵀ y_j, 0) for the `n` columns of x and y (d × n, ld d).
    pub(crate) fn column_quadratic(
        &self,
        x: &CudaView<'_, f64>,
        y: &CudaView<'_, f64>,
        d: usize,
        n: usize,
        out: &mut CudaViewMut<'_, f64>,
    ) -> Result<(), GpuError> {
        check_extent("column_quadratic x", x.len(), 0, d, n, d.max(1))?;
        check_extent("column_quadratic y", y.len(), 0, d, n, d.max(1))?;
        check_extent("column_quadratic out", out.len(), 0, n, 1, n.max(1))?;
        if n == 0 {
            return Ok(());
        }
        let (d32, n32) = (d as i32, n as i32);
        let warps_per_block = THREADS as usize / 32;
        let cfg = LaunchConfig {
            grid_dim: (n.div_ceil(warps_per_block) as u32, 1, 1),
            block_dim: (THREADS, 1, 1),
            shared_mem_bytes: 0,
        };
        let mut args = self.compute.launch_builder(&self.kernels.column_quadratic);
        args.arg(x).arg(y).arg(&d32).arg(&n32).arg(out);
        // SAFETY: warp j reads columns j < n of x and y and writes out[j], all checked above.
        unsafe { args.launch(cfg) }
            .map(|_| ())
            .map_err(launch_err("column_quadratic"))
    }

    /// The packed block Grams M_b = X_bᵀU_b + noise·I of every block of `table`.
    pub(crate) fn block_grams(
        &self,
        x: &CudaSlice<f64>,
        u: &CudaSlice<f64>,
        d: usize,
        table: &BlockTable,
        noise: f64,
        grams: &mut CudaSlice<f64>,
    ) -> Result<(), GpuError> {
        check_block_grams(&table.host, (x.len(), u.len(), grams.len()), d)?;
        let n_tiles = table.host.n_tiles();
        if n_tiles == 0 || d == 0 {
            return Ok(());
        }
        let d32 = d as i32;
        let cfg = LaunchConfig {
            grid_dim: (n_tiles as u32, 1, 1),
            block_dim: (32, 8, 1),
            shared_mem_bytes: 0,
        };
        let mut args = self.compute.launch_builder(&self.kernels.block_grams);
        args.arg(x)
            .arg(u)
            .arg(&d32)
            .arg(&table.starts)
            .arg(&table.gram_offsets)
            .arg(&table.tiles)
            .arg(&noise)
            .arg(grams);
        // SAFETY: the tiles were built from the same starts as the Gram offsets
        // (`block_table`), so each tile reads columns inside its block (< rows, checked) and
        // writes inside its block's m² Gram entries (< gram_len, checked).
        unsafe { args.launch(cfg) }
            .map(|_| ())
            .map_err(launch_err("block_grams"))
    }

    /// Per block of `blocks` (a range of the table): the own mean variance, and with `solve`
    /// the factor of M_b and V_b = U_b L_b⁻ᵀ in place in u, and w = (f32)(scale·V_b) when
    /// given. Writes own[b] and fail[b] (0, or the failing pivot + 1).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn block_factor_solve(
        &self,
        table: &BlockTable,
        blocks: std::ops::Range<usize>,
        grams: &mut CudaSlice<f64>,
        u: &mut CudaSlice<f64>,
        w: Option<&mut CudaSlice<f32>>,
        (d, scale, noise): (usize, f64, f64),
        solve: bool,
        own: &mut CudaSlice<f64>,
        fail: &mut CudaSlice<i32>,
    ) -> Result<(), GpuError> {
        let k = table.n_blocks();
        if blocks.start >= blocks.end || blocks.end > k {
            return Ok(());
        }
        check_block_factor_solve(
            &table.host,
            (grams.len(), u.len(), own.len(), fail.len()),
            w.as_ref().map(|w| w.len()),
            d,
        )?;
        // The kernel indexes blocks by blockIdx.x: shift the tables to the range's first.
        let first = blocks.start;
        let starts = table.starts.slice(first..);
        let offsets = table.gram_offsets.slice(first..);
        let mut own_v = own.slice_mut(first..);
        let mut fail_v = fail.slice_mut(first..);
        let null: u64 = 0;
        let (d32, solve32) = (d as i32, i32::from(solve));
        let cfg = LaunchConfig {
            grid_dim: ((blocks.end - first) as u32, 1, 1),
            block_dim: (THREADS, 1, 1),
            shared_mem_bytes: 0,
        };
        let mut args = self
            .compute
            .launch_builder(&self.kernels.block_factor_solve);
        args.arg(grams).arg(&offsets).arg(&starts).arg(u);
        match w {
            Some(w) => args.arg(w),
            None => args.arg(&null),
        };
        args.arg(&d32)
            .arg(&scale)
            .arg(&noise)
            .arg(&solve32)
            .arg(&mut own_v)
            .arg(&mut fail_v);
        // SAFETY: block i of the launch is table block first + i < k: it reads its own Gram
        // entries and u/w columns (inside the checked extents) and writes own/fail at its
        // index (k entries each, checked); a null w is never written.
        unsafe { args.launch(cfg) }
            .map(|_| ())
            .map_err(launch_err("block_factor_solve"))
    }

    /// Tiles (of `THREADS` target rows) of a chunk of `rows` rows.
    pub(crate) fn gain_tiles(rows: usize) -> usize {
        rows.div_ceil(THREADS as usize)
    }

    /// Per-tile partial gains of a panel's blocks over `rows` target rows (see the kernel):
    /// partial[offset + tile · n_blocks + i] for block first_block + i.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn panel_gains<T: CrossElem>(
        &self,
        e: &CudaSlice<T>,
        rows: usize,
        table: &BlockTable,
        blocks: std::ops::Range<usize>,
        (v, omega): (&CudaView<'_, f64>, &CudaView<'_, f64>),
        (noise, kind): (f64, i32),
        partial: &mut CudaSlice<f64>,
        offset: usize,
    ) -> Result<(), GpuError> {
        let n_blocks = blocks.len();
        if rows == 0 || n_blocks == 0 {
            return Ok(());
        }
        let col0 = table.host.starts[blocks.start] as usize;
        let cols = table.host.starts[blocks.end] as usize - col0;
        let tiles = rows.div_ceil(THREADS as usize);
        check_extent("panel_gains e", e.len(), 0, rows, cols, rows)?;
        check_extent("panel_gains v", v.len(), 0, rows, 1, rows)?;
        check_extent("panel_gains omega", omega.len(), 0, rows, 1, rows)?;
        check_extent(
            "panel_gains partial",
            partial.len(),
            offset,
            n_blocks,
            tiles,
            n_blocks,
        )?;
        let mut partial = partial.slice_mut(offset..);
        let lde = rows as i64;
        let (rows32, first32, nb32, col0_32) = (
            rows as i32,
            blocks.start as i32,
            n_blocks as i32,
            col0 as i32,
        );
        let cfg = LaunchConfig {
            grid_dim: (tiles as u32, n_blocks.min(65_535) as u32, 1),
            block_dim: (THREADS, 1, 1),
            shared_mem_bytes: 0,
        };
        let mut args = self.compute.launch_builder(T::gains_kernel(&self.kernels));
        args.arg(e)
            .arg(&lde)
            .arg(&rows32)
            .arg(&table.starts)
            .arg(&first32)
            .arg(&nb32)
            .arg(&col0_32)
            .arg(v)
            .arg(omega)
            .arg(&noise)
            .arg(&kind)
            .arg(&mut partial);
        // SAFETY: thread a < rows of tile t reads E[a, c] for the panel's columns c < cols
        // (rows × cols with ld rows, checked), v[a] and omega[a] (checked), and writes
        // partial[t · n_blocks + i] for i < n_blocks (checked).
        unsafe { args.launch(cfg) }
            .map(|_| ())
            .map_err(launch_err("panel_gains"))
    }

    /// v[a] ← max(v[a] − Σ_c E[a, c]², 0) for a < rows, over E's `cols` columns (ld rows).
    pub(crate) fn subtract_reduction<T: CrossElem>(
        &self,
        e: &CudaSlice<T>,
        rows: usize,
        cols: usize,
        v: &mut CudaViewMut<'_, f64>,
    ) -> Result<(), GpuError> {
        if rows == 0 {
            return Ok(());
        }
        check_extent("subtract_reduction e", e.len(), 0, rows, cols, rows)?;
        check_extent("subtract_reduction v", v.len(), 0, rows, 1, rows)?;
        let (lde, rows32, cols32) = (rows as i64, rows as i32, cols as i32);
        let mut args = self
            .compute
            .launch_builder(T::subtract_kernel(&self.kernels));
        args.arg(e).arg(&lde).arg(&rows32).arg(&cols32).arg(v);
        let cfg = LaunchConfig {
            grid_dim: (rows.div_ceil(THREADS as usize) as u32, 1, 1),
            block_dim: (THREADS, 1, 1),
            shared_mem_bytes: 0,
        };
        // SAFETY: thread a < rows reads E[a, 0..cols] and writes v[a], checked above.
        unsafe { args.launch(cfg) }
            .map(|_| ())
            .map_err(launch_err("subtract_reduction"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The checks before the Gram kernels accept the buffers the backend allocates for them
    /// (`GpuSteps::new`: x and u d × R, the Gram buffer `gram_len`, own and fail K, w d × R),
    /// for blocks of one row, of mixed sizes and one large block. Until 2026-12-24 the Gram
    /// buffer was checked as a matrix of leading dimension 1, which refused every request with
    /// two or more blocks on a GPU (found on an H200); this runs without one.
    #[test]
    fn the_gram_kernels_checks_accept_the_buffers_the_backend_allocates() {
        let layouts: [Vec<usize>; 4] = [
            (0..=20).collect(),        // 20 one-row blocks (activeft's shape)
            vec![0, 3, 3, 10, 45, 46], // mixed, one empty
            vec![0, 70],               // one block over several 32-row tiles
            vec![0],                   // no block
        ];
        for starts in &layouts {
            let layout = BlockLayout::new(starts).expect("layout");
            let (r, k) = (layout.rows(), layout.n_blocks());
            let want: usize = starts.windows(2).map(|w| (w[1] - w[0]).pow(2)).sum();
            assert_eq!(layout.gram_len(), want, "{starts:?}");
            for d in [1, 16] {
                let (xu, grams) = ((r * d).max(1), layout.gram_len().max(1));
                check_block_grams(&layout, (xu, xu, grams), d)
                    .unwrap_or_else(|e| panic!("{starts:?} d={d}: {e}"));
                for w in [None, Some(xu)] {
                    check_block_factor_solve(&layout, (grams, xu, k.max(1), k.max(1)), w, d)
                        .unwrap_or_else(|e| panic!("{starts:?} d={d}: {e}"));
                }
                if layout.gram_len() > 1 {
                    let short = layout.gram_len() - 1;
                    assert!(check_block_grams(&layout, (xu, xu, short), d).is_err());
                    assert!(check_block_factor_solve(&layout, (short, xu, k, k), None, d).is_err());
                }
                if r > 0 {
                    assert!(check_block_grams(&layout, (xu - 1, xu, grams), d).is_err());
                }
            }
        }
    }

    /// The kernel source compiles for Hopper with NVRTC (no GPU needed). Runs where libnvrtc
    /// is on the library path: scripts/setup.sh installs it into .venv and scripts/test.sh
    /// points LD_LIBRARY_PATH at it; without it the test says so and fails, unless
    /// AMF_SKIP_NVRTC is set (a machine that only builds).
    #[test]
    fn kernels_compile_with_nvrtc() {
        // SAFETY: only tries to dlopen libnvrtc.
        let present = unsafe { cudarc::nvrtc::sys::is_culib_present() };
        if !present && std::env::var_os("AMF_SKIP_NVRTC").is_some() {
            eprintln!("libnvrtc not found and AMF_SKIP_NVRTC is set: kernel compile not checked");
            return;
        }
        assert!(
            present,
            "libnvrtc is not on LD_LIBRARY_PATH (scripts/test.sh sets it from .venv; set AMF_SKIP_NVRTC=1 to skip)"
        );
        for capability in [(9, 0), (8, 0)] {
            let ptx = compile_source(capability).unwrap_or_else(|e| panic!("{capability:?}: {e}"));
            let text = ptx.to_src();
            for name in [
                "widen_scaled",
                "block_grams",
                "block_factor_solve",
                "panel_gains_f32",
                "subtract_reduction_f64",
            ] {
                assert!(text.contains(name), "{name} missing from the PTX");
            }
        }
    }
}
