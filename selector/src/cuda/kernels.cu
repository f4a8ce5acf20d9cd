// The GPU backend's own kernels, compiled at run time by NVRTC for the device's architecture
// (see kernels.rs). Everything else on the device is cuBLAS and cuSOLVER.
//
// Conventions: matrices are column-major with column stride `ld` (elements); candidate and
// target embeddings are columns (a row-major n x d request block is a column-major d x n
// matrix); "blocks" are the request's candidate blocks, whose rows (columns here) start at
// `starts[b]` (starts has n_blocks + 1 entries). Reductions run in a fixed order (no atomics),
// so that the same request gives the same answer bit for bit.

#define THREADS 256

// Sum of `x` over the thread block (blockDim.x == THREADS); every thread gets the sum.
__device__ double block_sum(double x, double* scratch) {
    for (int offset = 16; offset > 0; offset >>= 1) {
        x += __shfl_down_sync(0xffffffffu, x, offset);
    }
    const int warp = threadIdx.x >> 5;
    if ((threadIdx.x & 31) == 0) {
        scratch[warp] = x;
    }
    __syncthreads();
    double total = 0.0;
    if (threadIdx.x == 0) {
        for (int w = 0; w < THREADS / 32; ++w) {
            total += scratch[w];
        }
        scratch[THREADS / 32] = total;
    }
    __syncthreads();
    total = scratch[THREADS / 32];
    __syncthreads();
    return total;
}

// dst[i] = scale * src[i]: request rows (f32) to scaled kernel features psi (f64).
extern "C" __global__ void widen_scaled(const float* __restrict__ src, double* __restrict__ dst,
                                        long long n, double scale) {
    const long long step = (long long)gridDim.x * blockDim.x;
    for (long long i = blockIdx.x * (long long)blockDim.x + threadIdx.x; i < n; i += step) {
        dst[i] = scale * (double)src[i];
    }
}

// a = diag * I (n x n, ld n).
extern "C" __global__ void scaled_identity(double* __restrict__ a, int n, double diag) {
    const long long total = (long long)n * n;
    const long long step = (long long)gridDim.x * blockDim.x;
    for (long long i = blockIdx.x * (long long)blockDim.x + threadIdx.x; i < total; i += step) {
        a[i] = (i % n == i / n) ? diag : 0.0;
    }
}

// Copies the lower triangle of a (n x n, ld n) onto the upper one.
extern "C" __global__ void mirror_lower(double* __restrict__ a, int n) {
    const long long total = (long long)n * n;
    const long long step = (long long)gridDim.x * blockDim.x;
    for (long long i = blockIdx.x * (long long)blockDim.x + threadIdx.x; i < total; i += step) {
        const long long row = i % n, col = i / n;
        if (row < col) {
            a[i] = a[col + row * (long long)n];
        }
    }
}

// out[j] = max(x_j . y_j, 0) for the n columns of x and y (d x n, ld d): with y = C x, the
// posterior variance x^T C x of every column. One warp per column.
extern "C" __global__ void column_quadratic(const double* __restrict__ x,
                                            const double* __restrict__ y, int d, int n,
                                            double* __restrict__ out) {
    const long long col = (blockIdx.x * (long long)blockDim.x + threadIdx.x) >> 5;
    const int lane = threadIdx.x & 31;
    if (col >= n) {
        return;  // the whole warp leaves together
    }
    const double* xc = x + col * d;
    const double* yc = y + col * d;
    double s = 0.0;
    for (int i = lane; i < d; i += 32) {
        s += xc[i] * yc[i];
    }
    for (int offset = 16; offset > 0; offset >>= 1) {
        s += __shfl_down_sync(0xffffffffu, s, offset);
    }
    if (lane == 0) {
        out[col] = s > 0.0 ? s : 0.0;
    }
}

// Block Gram matrices M_b = X_b^T U_b + noise * I (m_b x m_b, packed at grams + goff[b]) of
// the candidate columns X (d x R) and U = C X (d x R). One thread block (32 x 8 threads) per
// 32 x 32 tile; `tiles` lists (block, tile row, tile column) triples with tile row >= tile
// column (the factorisation reads the lower triangle only).
#define TILE 32
extern "C" __global__ void block_grams(const double* __restrict__ x, const double* __restrict__ u,
                                       int d, const int* __restrict__ starts,
                                       const long long* __restrict__ goff,
                                       const int* __restrict__ tiles, double noise,
                                       double* __restrict__ grams) {
    __shared__ double xs[TILE][TILE + 1];
    __shared__ double us[TILE][TILE + 1];
    const int b = tiles[3 * blockIdx.x];
    const int i0 = tiles[3 * blockIdx.x + 1] * TILE;
    const int j0 = tiles[3 * blockIdx.x + 2] * TILE;
    const int r0 = starts[b];
    const int m = starts[b + 1] - r0;
    const int tx = threadIdx.x;  // 0..31: output column j0 + tx, and the k of the loads
    const int ty = threadIdx.y;  // 0..7: output rows i0 + ty + 8q
    double acc[4] = {0.0, 0.0, 0.0, 0.0};
    for (int k0 = 0; k0 < d; k0 += TILE) {
        for (int q = 0; q < 4; ++q) {
            const int col = ty + 8 * q;  // tile-local column of X_b (i) and of U_b (j)
            const int k = k0 + tx;
            const bool in_k = k < d;
            xs[tx][col] = (in_k && i0 + col < m) ? x[k + (long long)(r0 + i0 + col) * d] : 0.0;
            us[tx][col] = (in_k && j0 + col < m) ? u[k + (long long)(r0 + j0 + col) * d] : 0.0;
        }
        __syncthreads();
        for (int kk = 0; kk < TILE; ++kk) {
            const double uj = us[kk][tx];
            for (int q = 0; q < 4; ++q) {
                acc[q] += xs[kk][ty + 8 * q] * uj;
            }
        }
        __syncthreads();
    }
    double* g = grams + goff[b];
    const int j = j0 + tx;
    for (int q = 0; q < 4; ++q) {
        const int i = i0 + ty + 8 * q;
        if (i < m && j < m) {
            g[i + (long long)j * m] = acc[q] + (i == j ? noise : 0.0);
        }
    }
}

// Per candidate block (one thread block each, THREADS threads): the mean posterior variance
// of its own rows (diag(M_b) - noise), then, with `solve`, the Cholesky factor M_b = L_b L_b^T
// in place (lower triangle) and V_b = U_b L_b^-T over U's columns of the block, in place; with
// `w`, also w = (float)(scale * V_b). A non-positive or non-finite pivot j sets fail[b] = j + 1
// and leaves the block's columns unsolved.
extern "C" __global__ void block_factor_solve(double* __restrict__ grams,
                                              const long long* __restrict__ goff,
                                              const int* __restrict__ starts, double* __restrict__ u,
                                              float* __restrict__ w, int d, double scale,
                                              double noise, int solve, double* __restrict__ own,
                                              int* __restrict__ fail) {
    __shared__ double scratch[THREADS / 32 + 1];
    __shared__ int failed;
    const int b = blockIdx.x;
    const int r0 = starts[b];
    const int m = starts[b + 1] - r0;
    double* g = grams + goff[b];

    double part = 0.0;
    for (int i = threadIdx.x; i < m; i += THREADS) {
        const double v = g[i + (long long)i * m] - noise;
        part += v > 0.0 ? v : 0.0;
    }
    const double total = block_sum(part, scratch);
    if (threadIdx.x == 0) {
        own[b] = total / m;
        fail[b] = 0;
        failed = 0;
    }
    if (!solve) {
        return;
    }
    __syncthreads();

    // Left-looking Cholesky, one column at a time.
    for (int j = 0; j < m; ++j) {
        double sq = 0.0;
        for (int k = threadIdx.x; k < j; k += THREADS) {
            const double l = g[j + (long long)k * m];
            sq += l * l;
        }
        sq = block_sum(sq, scratch);
        if (threadIdx.x == 0) {
            const double pivot = g[j + (long long)j * m] - sq;
            if (pivot > 0.0 && isfinite(pivot)) {
                g[j + (long long)j * m] = sqrt(pivot);
            } else {
                failed = j + 1;
            }
        }
        __syncthreads();
        if (failed) {
            break;
        }
        const double ljj = g[j + (long long)j * m];
        for (int i = j + 1 + threadIdx.x; i < m; i += THREADS) {
            double s = g[i + (long long)j * m];
            for (int k = 0; k < j; ++k) {
                s -= g[i + (long long)k * m] * g[j + (long long)k * m];
            }
            g[i + (long long)j * m] = s / ljj;
        }
        __syncthreads();
    }
    if (failed) {
        if (threadIdx.x == 0) {
            fail[b] = failed;
        }
        return;
    }

    // Row r of V_b solves L_b y = (row r of U_b)^T: forward substitution, one thread per row.
    double* ub = u + (long long)r0 * d;
    float* wb = w ? w + (long long)r0 * d : 0;
    for (int r = threadIdx.x; r < d; r += THREADS) {
        for (int j = 0; j < m; ++j) {
            double y = ub[r + (long long)j * d];
            for (int k = 0; k < j; ++k) {
                y -= g[j + (long long)k * m] * ub[r + (long long)k * d];
            }
            y /= g[j + (long long)j * m];
            ub[r + (long long)j * d] = y;
            if (wb) {
                wb[r + (long long)j * d] = (float)(scale * y);
            }
        }
    }
}

// Gains of a panel of blocks over a chunk of target rows. e holds E = Phi_chunk^T W (rows x
// panel columns, ld lde); the panel's blocks are first_block .. first_block + n_blocks and
// its columns start at candidate row col0. Thread a of tile blockIdx.x is target row a of the
// chunk: red_ab = sum over the block's columns of E[a, c]^2, clamped to [0, v_a], gives
// omega_a * (kind 0, amf) 1/2 ln(1 + red/(v - red + noise)) or (kind 1, vtl) red, summed over
// the tile into partial[tile * n_blocks + block - first_block].
template <typename T>
__device__ void panel_gains(const T* __restrict__ e, long long lde, int rows,
                            const int* __restrict__ starts, int first_block, int n_blocks,
                            int col0, const double* __restrict__ v,
                            const double* __restrict__ omega, double noise, int kind,
                            double* __restrict__ partial) {
    __shared__ double scratch[THREADS / 32 + 1];
    const int a = blockIdx.x * THREADS + threadIdx.x;
    for (int pb = blockIdx.y; pb < n_blocks; pb += gridDim.y) {
        const int b = first_block + pb;
        double gain = 0.0;
        if (a < rows) {
            const int c0 = starts[b] - col0;
            const int c1 = starts[b + 1] - col0;
            double red = 0.0;
            for (int c = c0; c < c1; ++c) {
                const double x = (double)e[a + (long long)c * lde];
                red += x * x;
            }
            const double va = v[a];
            red = fmin(fmax(red, 0.0), va);
            gain = kind == 0 ? 0.5 * log1p(red / (va - red + noise)) : red;
            gain *= omega[a];
        }
        const double total = block_sum(gain, scratch);
        if (threadIdx.x == 0) {
            partial[(long long)blockIdx.x * n_blocks + pb] = total;
        }
    }
}

extern "C" __global__ void panel_gains_f32(const float* __restrict__ e, long long lde, int rows,
                                           const int* __restrict__ starts, int first_block,
                                           int n_blocks, int col0, const double* __restrict__ v,
                                           const double* __restrict__ omega, double noise,
                                           int kind, double* __restrict__ partial) {
    panel_gains<float>(e, lde, rows, starts, first_block, n_blocks, col0, v, omega, noise, kind,
                       partial);
}

extern "C" __global__ void panel_gains_f64(const double* __restrict__ e, long long lde, int rows,
                                           const int* __restrict__ starts, int first_block,
                                           int n_blocks, int col0, const double* __restrict__ v,
                                           const double* __restrict__ omega, double noise,
                                           int kind, double* __restrict__ partial) {
    panel_gains<double>(e, lde, rows, starts, first_block, n_blocks, col0, v, omega, noise, kind,
                        partial);
}

// v_a <- max(v_a - sum_c E[a, c]^2, 0) over the `cols` columns of e (rows x cols, ld lde):
// the target variances after observing the block whose W gave E.
template <typename T>
__device__ void subtract_reduction(const T* __restrict__ e, long long lde, int rows, int cols,
                                   double* __restrict__ v) {
    const int a = blockIdx.x * blockDim.x + threadIdx.x;
    if (a >= rows) {
        return;
    }
    double red = 0.0;
    for (int c = 0; c < cols; ++c) {
        const double x = (double)e[a + (long long)c * lde];
        red += x * x;
    }
    const double left = v[a] - red;
    v[a] = left > 0.0 ? left : 0.0;
}

extern "C" __global__ void subtract_reduction_f32(const float* __restrict__ e, long long lde,
                                                  int rows, int cols, double* __restrict__ v) {
    subtract_reduction<float>(e, lde, rows, cols, v);
}

extern "C" __global__ void subtract_reduction_f64(const double* __restrict__ e, long long lde,
                                                  int rows, int cols, double* __restrict__ v) {
    subtract_reduction<double>(e, lde, rows, cols, v);
}
