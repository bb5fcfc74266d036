/* Compiled inner loops of the feeder vision. vision/kernels.py imports them; vision/identify.py,
 * vision/components.py and vision/forest.py call them.
 *
 * Why C: the concentric circle fit, the component statistics and the background's block means are short
 * loops per washer or per pixel that numpy can only express as many whole-array passes, each over a few
 * kilobytes; their overhead, not the arithmetic, was most of identify's time (issue 9, speed). The loops do
 * the same arithmetic as the array versions they replace (tests/vision_reference.py is the oracle,
 * tests/test_vision_fast_path.py compares them), in the same order where the order changes the rounding.
 *
 * Only the CPython buffer protocol is used (no numpy headers): the wrapper passes C-contiguous arrays of
 * the stated element types, and every buffer's length is checked against the dimensions before a read.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#define MAX_RAYS 256
#define FOREST_LANES 8

/* The element of rank k (0-based) of v[0..n), as if sorted ascending (Hoare's selection; reorders v). */
static double select_k(double *v, int n, int k)
{
    int lo = 0, hi = n - 1;
    while (lo < hi) {
        double pivot = v[(lo + hi) / 2];
        int i = lo, j = hi;
        while (i <= j) {
            while (v[i] < pivot)
                i++;
            while (v[j] > pivot)
                j--;
            if (i <= j) {
                double t = v[i];
                v[i] = v[j];
                v[j] = t;
                i++;
                j--;
            }
        }
        if (k <= j)
            hi = j;
        else if (k >= i)
            lo = i;
        else
            break;
    }
    return v[k];
}

/* Quantile q of the finite values among v[0..n) the way the array version takes it: sorted, the element
 * at floor(q * (count - 1)); NaN when there is none. Reorders v. */
static double quantile_finite(double *v, int n, double q)
{
    int count = 0;
    for (int i = 0; i < n; i++)
        if (isfinite(v[i]))
            v[count++] = v[i];
    if (count == 0)
        return NAN;
    int k = (int)floor(q * (double)(count - 1));
    if (k < 0)
        k = 0;
    if (k > count - 1)
        k = count - 1;
    return select_k(v, count, k);
}

/* Element of rank `mid` among n uint8 values (what np.partition(x, mid)[mid] gives). */
static int rank_u8(const uint8_t *v, int n, int mid)
{
    int hist[256];
    memset(hist, 0, sizeof hist);
    for (int i = 0; i < n; i++)
        hist[v[i]]++;
    int seen = 0;
    for (int g = 0; g < 256; g++) {
        seen += hist[g];
        if (seen > mid)
            return g;
    }
    return 255;
}

/* Solve the 4x4 system m x = b by Gaussian elimination with partial pivoting (m, b overwritten). */
static void solve4(double m[4][4], double b[4], double x[4])
{
    for (int c = 0; c < 4; c++) {
        int p = c;
        for (int r = c + 1; r < 4; r++)
            if (fabs(m[r][c]) > fabs(m[p][c]))
                p = r;
        if (p != c) {
            for (int k = 0; k < 4; k++) {
                double t = m[c][k];
                m[c][k] = m[p][k];
                m[p][k] = t;
            }
            double t = b[c];
            b[c] = b[p];
            b[p] = t;
        }
        for (int r = c + 1; r < 4; r++) {
            double f = m[r][c] / m[c][c];
            for (int k = c; k < 4; k++)
                m[r][k] -= f * m[c][k];
            b[r] -= f * b[c];
        }
    }
    for (int c = 3; c >= 0; c--) {
        double s = b[c];
        for (int k = c + 1; k < 4; k++)
            s -= m[c][k] * x[k];
        x[c] = s / m[c][c];
    }
}

/* Sub-pixel radius where a ray crosses level `thr` between samples k - 1 and k (k >= 1), as the array
 * version computes it: the fraction in float32, the radius in double. */
static double crossing(const uint8_t *ray, Py_ssize_t stride, int k, int n_samp, float thr,
                       const double *frac, double dstep, double r_scan)
{
    int k1 = k < 1 ? 1 : (k > n_samp - 1 ? n_samp - 1 : k);
    float v1 = (float)ray[(Py_ssize_t)k1 * stride];
    float v0 = (float)ray[(Py_ssize_t)(k1 - 1) * stride];
    float denom = v1 - v0;
    float t = fabsf(denom) > 1e-6f ? (thr - v0) / (denom == 0.0f ? 1.0f : denom) : 0.5f;
    if (t < 0.0f)
        t = 0.0f;
    if (t > 1.0f)
        t = 1.0f;
    return (frac[k1 - 1] + (double)t * dstep) * r_scan;
}

/* One sample index k of the edge search over all rays j: the first k where the ray is dark (<= tf), where
 * it turns bright after a dark sample (prev, the samples at k - 1; the same row at k = 0, which never
 * turns), and where it is at or below its half level th[j]; only samples on the image (k < kin[j]) count.
 * Written with masks of 0 / -1 so that the compiler runs it in SIMD lanes. */
static void edge_pass(const uint8_t *restrict row, const uint8_t *restrict prev, const int16_t *restrict kin,
                      const int16_t *restrict th, int16_t *restrict k_dark, int16_t *restrict k_bright,
                      int16_t *restrict k_half, Py_ssize_t n, int16_t k, int16_t tf)
{
    for (Py_ssize_t j = 0; j < n; j++) {
        const int16_t v = row[j], pv = prev[j];
        const int16_t in = -(int16_t)(k < kin[j]);
        const int16_t dark = -(int16_t)(v <= tf), was_dark = -(int16_t)(pv <= tf);
        const int16_t m_dark = in & dark & -(int16_t)(k_dark[j] < 0);
        const int16_t m_bright = in & ~dark & was_dark & -(int16_t)(k_bright[j] < 0);
        const int16_t m_half = in & -(int16_t)(v <= th[j]) & -(int16_t)(k_half[j] < 0);
        k_dark[j] = (int16_t)((k_dark[j] & ~m_dark) | (k & m_dark));
        k_bright[j] = (int16_t)((k_bright[j] & ~m_bright) | (k & m_bright));
        k_half[j] = (int16_t)((k_half[j] & ~m_half) | (k & m_half));
    }
}

/* The grey level a uint8 sample v must not exceed to be at or below the level t (v <= t): t's floor,
 * clamped to [-1, 255]; -1 (no sample) for a negative or NaN t. The clamp comes before the conversion,
 * which is undefined for a float outside int16 or NaN. */
static int16_t at_or_below(float t)
{
    if (!(t >= 0.0f))
        return -1;
    if (t >= 255.0f)
        return 255;
    return (int16_t)floorf(t);
}

static int check_len(const Py_buffer *b, Py_ssize_t items, Py_ssize_t itemsize, const char *name)
{
    if (b->len != items * itemsize) {
        PyErr_Format(PyExc_ValueError, "fit_concentric: %s has %zd bytes, expected %zd", name, b->len,
                     items * itemsize);
        return -1;
    }
    return 0;
}

/* How many samples of ray (cos_t, sin_t) from (cx, cy) lie on an h x w image: a prefix, the centre being
 * inside; 0 when the centre is outside. Sample k sits at (l0 + k step) r_outer; bilinear sampling reads one
 * pixel right and below, hence w - 1; a hair of margin keeps float32 maps from rounding outside. The
 * arithmetic of the array version (tests/vision_reference.py, samples_inside_reference). */
static int samples_inside(double cx, double cy, double cos_t, double sin_t, double r_outer, double l0,
                          int n_samp, int h, int w)
{
    if (!(cx >= 0 && cy >= 0 && cx <= w - 1 && cy <= h - 1))
        return 0;
    const double tx = cos_t > 1e-12 ? (w - 1 - cx) / cos_t : (cos_t < -1e-12 ? -cx / cos_t : INFINITY);
    const double ty = sin_t > 1e-12 ? (h - 1 - cy) / sin_t : (sin_t < -1e-12 ? -cy / sin_t : INFINITY);
    const double t_max = tx < ty ? tx : ty;
    const double step = (1.0 - l0) / n_samp;
    double k = floor((t_max / r_outer - l0) / step - 1e-4) + 1;
    if (isnan(k))
        return 0;
    if (k > n_samp)
        return n_samp;
    return k < 0 ? 0 : (int)k;
}

/* fit_concentric(samples, n_samp, n_rays, n, centres, h, w, r_scan, radii0, frac, cos, sin, threshold, out,
 *                good)
 *
 * samples: uint8 (n_samp, n_rays, n), sample k of ray a of washer i, sampled on an h x w image around
 * centres, float64 (n, 2); r_scan, radii0: float64 (n,); frac: float64 (n_samp,), sample radii as
 * fractions of r_scan (frac[0] is where the rays start); cos, sin: float64 (n_rays,); threshold: the frame's
 * level. Only the samples that lie on the image (a prefix of each ray) may give an edge.
 * out: float64 (n, 4) written with (dx, dy, r_tip, r_hole) per washer, the centre offset from the initial
 * centre, the tip radius and the hole radius (NaN where not trusted); good: uint8 (n,), 1 where the fit holds.
 */
static PyObject *fit_concentric(PyObject *self, PyObject *args)
{
    Py_buffer sb, kb, rsb, r0b, fb, cb, snb, ob, gb;
    int n_samp, n_rays, n, h, w;
    double threshold;
    if (!PyArg_ParseTuple(args, "y*iiiy*iiy*y*y*y*y*dw*w*", &sb, &n_samp, &n_rays, &n, &kb, &h, &w, &rsb,
                          &r0b, &fb, &cb, &snb, &threshold, &ob, &gb))
        return NULL;
    PyObject *result = NULL;
    /* n_samp <= 32767: the edge indices are int16 (so that the edge pass below runs in SIMD lanes); checked
     * first, so that the byte counts below cannot overflow. */
    if (n_samp < 2 || n_samp > 32767 || n_rays < 4 || n_rays > MAX_RAYS || n < 0 || h < 1 || w < 1) {
        PyErr_Format(PyExc_ValueError,
                     "fit_concentric: bad shape (%d samples (2..32767), %d rays (4..%d), %d washers, %d x %d)",
                     n_samp, n_rays, MAX_RAYS, n, w, h);
        goto done;
    }
    const Py_ssize_t n_all = (Py_ssize_t)n_rays * n;
    if (check_len(&sb, (Py_ssize_t)n_samp * n_all, 1, "samples") ||
        check_len(&kb, (Py_ssize_t)n * 2, 8, "centres") ||
        check_len(&rsb, n, 8, "r_scan") || check_len(&r0b, n, 8, "radii0") ||
        check_len(&fb, n_samp, 8, "frac") || check_len(&cb, n_rays, 8, "cos") ||
        check_len(&snb, n_rays, 8, "sin") || check_len(&ob, (Py_ssize_t)n * 4, 8, "out") ||
        check_len(&gb, n, 1, "good"))
        goto done;

    const uint8_t *s = sb.buf;
    const double *centres = kb.buf;
    const double *r_scan = rsb.buf, *radii0 = r0b.buf, *frac = fb.buf, *cos_t = cb.buf, *sin_t = snb.buf;
    double *out = ob.buf;
    uint8_t *good_out = gb.buf;
    const int A = n_rays, mid = n_rays / 2;
    const double dstep = frac[1] - frac[0];
    const float t_frame = (float)threshold;
    const int16_t tf = at_or_below(t_frame);

    /* Per ray (j = a * n + i): darkest sample, then as int16: the samples on the image, the half level's
     * whole part and the three edge indices. */
    uint8_t *ray_min = PyMem_RawMalloc((size_t)n_all + 1);
    int16_t *edges = PyMem_RawMalloc(sizeof(int16_t) * (5 * (size_t)n_all + 1));
    float *t_half = PyMem_RawMalloc(sizeof(float) * ((size_t)n + 1));
    if (!ray_min || !edges || !t_half) {
        PyMem_RawFree(ray_min);
        PyMem_RawFree(edges);
        PyMem_RawFree(t_half);
        PyErr_NoMemory();
        goto done;
    }
    int16_t *k_dark = edges, *k_bright = edges + n_all, *k_half = edges + 2 * n_all, *th = edges + 3 * n_all;
    int16_t *kin = edges + 4 * n_all;

    Py_BEGIN_ALLOW_THREADS
    /* The passes over the samples run over all rays at once, k outermost: the rays of a sample index are
     * contiguous, so these loops read the samples once, in order. */
    memcpy(ray_min, s, (size_t)n_all);
    for (int k = 1; k < n_samp; k++) {
        const uint8_t *row = s + (Py_ssize_t)k * n_all;
        for (Py_ssize_t j = 0; j < n_all; j++)
            ray_min[j] = row[j] < ray_min[j] ? row[j] : ray_min[j];
    }
    /* Local levels of each washer: the ring (median over the rays of each ray's darkest sample) and the
     * hole (median of the first samples); too little contrast for a half level (a grey, very reflective
     * washer): the frame's threshold. */
    for (int i = 0; i < n; i++) {
        uint8_t rm[MAX_RAYS], first[MAX_RAYS];
        for (int a = 0; a < A; a++) {
            rm[a] = ray_min[(Py_ssize_t)a * n + i];
            first[a] = s[(Py_ssize_t)a * n + i];
        }
        const float ring = (float)rank_u8(rm, A, mid);
        const float hole = (float)rank_u8(first, A, mid);
        t_half[i] = hole - ring > 20.0f ? 0.5f * (hole + ring) : t_frame;
        for (int a = 0; a < A; a++)
            th[(Py_ssize_t)a * n + i] = at_or_below(t_half[i]);
    }
    /* Rays of a washer near the edge leave the image: only their samples on it count. */
    for (int i = 0; i < n; i++) {
        const double cx = centres[2 * i], cy = centres[2 * i + 1], r = r_scan[i];
        const int near = cx < r || cy < r || cx > w - 1 - r || cy > h - 1 - r;
        for (int a = 0; a < A; a++)
            kin[(Py_ssize_t)a * n + i] =
                (int16_t)(near ? samples_inside(cx, cy, cos_t[a], sin_t[a], r, frac[0], n_samp, h, w) : n_samp);
    }
    /* First dark sample (hole edge), first bright sample after a dark one (outer edge), first sample at
     * or below the half level (half-level hole edge); -1 where none lies on the image. */
    for (Py_ssize_t j = 0; j < n_all; j++)
        k_dark[j] = k_bright[j] = k_half[j] = -1;
    for (int k = 0; k < n_samp; k++) {
        const uint8_t *row = s + (Py_ssize_t)k * n_all;
        edge_pass(row, k > 0 ? row - n_all : row, kin, th, k_dark, k_bright, k_half, n_all, (int16_t)k, tf);
    }
    double x[2 * MAX_RAYS], y[2 * MAX_RAYS], b[2 * MAX_RAYS], base[2 * MAX_RAYS], w[2 * MAX_RAYS];
    double dist[2 * MAX_RAYS], resid[2 * MAX_RAYS], tmp[2 * MAX_RAYS], r_half[MAX_RAYS];
    int g_half[MAX_RAYS];
    for (int i = 0; i < n; i++) {
        for (int a = 0; a < A; a++) {
            const Py_ssize_t j = (Py_ssize_t)a * n + i;
            const uint8_t *ray = s + j;
            int g_in = k_dark[j] >= 1, g_out = k_bright[j] >= 1;
            g_half[a] = k_half[j] >= 1;
            double r_in = crossing(ray, n_all, k_dark[j], n_samp, t_frame, frac, dstep, r_scan[i]);
            double r_out = crossing(ray, n_all, k_bright[j], n_samp, t_frame, frac, dstep, r_scan[i]);
            r_half[a] = crossing(ray, n_all, k_half[j], n_samp, t_half[i], frac, dstep, r_scan[i]);
            x[a] = r_in * cos_t[a];
            y[a] = r_in * sin_t[a];
            x[A + a] = r_out * cos_t[a];
            y[A + a] = r_out * sin_t[a];
            /* The hole edge is a clean circle, the outer edge zig-zags over the teeth: trust it less. */
            base[a] = g_in ? 1.0 : 0.0;
            base[A + a] = g_out ? 0.3 : 0.0;
        }
        for (int r = 0; r < 2 * A; r++) {
            b[r] = x[r] * x[r] + y[r] * y[r];
            w[r] = base[r];
        }
        double sol[4] = {0, 0, 0, 0}, rad[2] = {0, 0};
        for (int it = 0; it < 2; it++) {
            /* Normal equations of 2x cx + 2y cy + c_in [hole] + c_out [outer] = x^2 + y^2, summed over the
             * rows in order. */
            double f0 = 0, f1 = 0, f2 = 0, f3 = 0, f4 = 0, p[2][4] = {{0, 0, 0, 0}, {0, 0, 0, 0}};
            for (int r = 0; r < 2 * A; r++) {
                double wx = w[r] * x[r], wy = w[r] * y[r], wb = w[r] * b[r];
                f0 += wx * x[r];
                f1 += wx * y[r];
                f2 += wy * y[r];
                f3 += wb * x[r];
                f4 += wb * y[r];
                double *pp = p[r >= A];
                pp[0] += wx;
                pp[1] += wy;
                pp[2] += w[r];
                pp[3] += wb;
            }
            double m[4][4] = {
                {4 * f0 + 1e-6, 4 * f1, 2 * p[0][0], 2 * p[1][0]},
                {4 * f1, 4 * f2 + 1e-6, 2 * p[0][1], 2 * p[1][1]},
                {2 * p[0][0], 2 * p[0][1], p[0][2] + 1e-6, 0.0},
                {2 * p[1][0], 2 * p[1][1], 0.0, p[1][2] + 1e-6},
            };
            double rhs[4] = {2 * f3, 2 * f4, p[0][3], p[1][3]};
            solve4(m, rhs, sol);
            double cc = sol[0] * sol[0] + sol[1] * sol[1];
            rad[0] = sqrt(fmax(sol[2] + cc, 0.0));
            rad[1] = sqrt(fmax(sol[3] + cc, 0.0));
            int nb = 0;
            for (int r = 0; r < 2 * A; r++) {
                double dx = x[r] - sol[0], dy = y[r] - sol[1];
                dist[r] = sqrt(dx * dx + dy * dy);
                resid[r] = fabs(dist[r] - rad[r >= A]);
                if (base[r] > 0)
                    tmp[nb++] = resid[r];
            }
            /* Outliers: debris on a ray, a tooth tip that did not threshold, a neighbour's edge. */
            double med = quantile_finite(tmp, nb, 0.5);
            double scale = isnan(med) ? NAN : fmax(1.0, 3.0 * med);
            for (int r = 0; r < 2 * A; r++)
                w[r] = resid[r] <= scale ? base[r] : 0.0;
        }
        int n_in = 0, n_out = 0, n_use = 0;
        for (int a = 0; a < A; a++) {
            n_in += w[a] > 0;
            n_out += w[A + a] > 0;
        }
        const double cx = sol[0], cy = sol[1], r0 = radii0[i];
        int good = n_in + n_out >= 8 && isfinite(sol[0]) && isfinite(sol[1]) && isfinite(sol[2]) &&
                   isfinite(sol[3]) && hypot(cx, cy) < 0.5 * r0;
        for (int a = 0; a < A; a++)
            tmp[a] = base[A + a] > 0 ? dist[A + a] : NAN;
        const double r_tip = quantile_finite(tmp, A, 0.9);
        good = good && isfinite(r_tip) && r_tip > 0.5 * r0 && r_tip < 1.25 * r0;
        /* Hole radius: median distance of the half-level hole points from the fitted centre, on the rays
         * whose hole point was an inlier of the fit; trusted when half the rays give one and they lie on a
         * circle. */
        double d_half[MAX_RAYS];
        for (int a = 0; a < A; a++) {
            int use = w[a] > 0 && g_half[a];
            n_use += use;
            double hx = r_half[a] * cos_t[a] - cx, hy = r_half[a] * sin_t[a] - cy;
            d_half[a] = use ? sqrt(hx * hx + hy * hy) : NAN;
            tmp[a] = d_half[a];
        }
        const double r_hole = quantile_finite(tmp, A, 0.5);
        for (int a = 0; a < A; a++)
            tmp[a] = fabs(d_half[a] - r_hole);
        const double spread = quantile_finite(tmp, A, 0.5);
        int hole_ok = good && n_use >= A / 2 && spread < 0.5 && r_hole > 0.3 * r0 && r_hole < r_tip;
        out[4 * i + 0] = cx;
        out[4 * i + 1] = cy;
        out[4 * i + 2] = r_tip;
        out[4 * i + 3] = hole_ok ? r_hole : NAN;
        good_out[i] = (uint8_t)good;
    }
    Py_END_ALLOW_THREADS
    PyMem_RawFree(ray_min);
    PyMem_RawFree(edges);
    PyMem_RawFree(t_half);
    result = Py_None;
    Py_INCREF(result);
done:
    PyBuffer_Release(&sb);
    PyBuffer_Release(&kb);
    PyBuffer_Release(&rsb);
    PyBuffer_Release(&r0b);
    PyBuffer_Release(&fb);
    PyBuffer_Release(&cb);
    PyBuffer_Release(&snb);
    PyBuffer_Release(&ob);
    PyBuffer_Release(&gb);
    return result;
}

/* Union-find over runs: the root of run r, halving the path on the way. */
static int32_t find_root(int32_t *parent, int32_t r)
{
    while (parent[r] != r) {
        parent[r] = parent[parent[r]];
        r = parent[r];
    }
    return r;
}

static void unite(int32_t *parent, int32_t a, int32_t b)
{
    a = find_root(parent, a);
    b = find_root(parent, b);
    if (a < b)
        parent[b] = a;
    else if (b < a)
        parent[a] = b;
}

/* Index of the first non-zero (set) or zero (clear) byte of row[x..w), or w; 16 bytes at a time where
 * SSE2 is there (every x86-64), else 8 at a time with the has-zero-byte trick. */
#if defined(__SSE2__)
#include <emmintrin.h>
static int next_byte(const uint8_t *row, int x, int w, int want_set)
{
    const __m128i zero = _mm_setzero_si128();
    while (w - x >= 16) { /* not x + 16 <= w: that overflows for a row of nearly INT_MAX bytes */
        __m128i v = _mm_loadu_si128((const __m128i *)(row + x));
        unsigned is_zero = (unsigned)_mm_movemask_epi8(_mm_cmpeq_epi8(v, zero));
        unsigned hit = want_set ? (~is_zero & 0xFFFFu) : is_zero;
        if (hit)
            return x + __builtin_ctz(hit);
        x += 16;
    }
    while (x < w && (row[x] != 0) != want_set)
        x++;
    return x;
}
#else
static int next_byte(const uint8_t *row, int x, int w, int want_set)
{
    const uint64_t lo7 = 0x7F7F7F7F7F7F7F7FULL;
    while (w - x >= 8) {
        uint64_t v;
        memcpy(&v, row + x, 8);
        /* high bit of each byte set exactly where that byte of v is non-zero */
        uint64_t nz = (((v & lo7) + lo7) | v) & ~lo7;
        uint64_t hit = want_set ? nz : (~nz & ~lo7);
        if (hit) {
            uint8_t bytes[8];
            memcpy(bytes, &hit, 8);
            for (int k = 0; k < 8; k++)
                if (bytes[k])
                    return x + k; /* in memory order, whatever the byte order of the machine */
        }
        x += 8;
    }
    while (x < w && (row[x] != 0) != want_set)
        x++;
    return x;
}
#endif

typedef struct {
    int32_t y, x0, x1; /* row, first and last column (inclusive) */
} Run;

typedef struct {
    int64_t area, sum_x, sum_y;
    int32_t left, top, right, bottom;
    int32_t key_row, key_col; /* first 2x2 block of the component, in block raster order */
    int32_t root;
} Comp;

static int comp_order(const void *pa, const void *pb)
{
    const Comp *a = pa, *b = pb;
    if (a->key_row != b->key_row)
        return a->key_row < b->key_row ? -1 : 1;
    if (a->key_col != b->key_col)
        return a->key_col < b->key_col ? -1 : 1;
    return 0;
}

/* component_table(mask, h, w) -> bytearray of packed records
 *
 * The statistics cv2.connectedComponentsWithStats gives for the 8-connected components of a uint8 mask
 * (non-zero = foreground), without the background: per component left, top, width, height, area (int32)
 * and the centroid x, y (float64), in OpenCV's label order.
 *
 * How: the mask is cut into horizontal runs of foreground (found 8 bytes at a time), runs of consecutive
 * rows that touch (8-connectivity: columns overlap by at least a diagonal) are united, and each union's
 * statistics are summed from its runs; no label image is written. OpenCV's block-based labellers (BBDT,
 * Spaghetti) number a component by the first 2x2 block, in block raster order, holding one of its pixels,
 * so the components are sorted by that block. Sums are exact integers; a centroid is sum / area in
 * double, as OpenCV computes it. tests/test_vision_fast_path.py compares all of it with OpenCV.
 */
static PyObject *component_table(PyObject *self, PyObject *args)
{
    Py_buffer mb;
    int h, w;
    if (!PyArg_ParseTuple(args, "y*ii", &mb, &h, &w))
        return NULL;
    PyObject *result = NULL;
    Run *runs = NULL;
    int32_t *parent = NULL, *comp_of = NULL;
    Comp *comps = NULL;
    if (h < 1 || w < 1 || mb.len != (Py_ssize_t)h * w) {
        PyErr_Format(PyExc_ValueError, "component_table: %zd bytes for a %d x %d mask", mb.len, h, w);
        goto done;
    }
    /* Areas are int32 in the table (as in OpenCV's CV_32S statistics), and so are the run indices below:
     * a mask with more pixels could give a component an area, or the mask more runs, than they hold. */
    if ((Py_ssize_t)h * w > INT32_MAX) {
        PyErr_Format(PyExc_ValueError, "component_table: a %d x %d mask has more than %d pixels", w, h,
                     INT32_MAX);
        goto done;
    }
    const uint8_t *mask = mb.buf;
    /* a few runs per row is typical; the array grows by doubling beyond that */
    Py_ssize_t cap = 16 * (Py_ssize_t)h + 1024, n_runs = 0;
    runs = PyMem_RawMalloc(sizeof(Run) * cap);
    if (!runs) {
        PyErr_NoMemory();
        goto done;
    }
    int oom = 0;
    Py_ssize_t n_comp = 0;
    Py_BEGIN_ALLOW_THREADS
    for (int y = 0; y < h && !oom; y++) {
        const uint8_t *row = mask + (Py_ssize_t)y * w;
        int x = next_byte(row, 0, w, 1);
        while (x < w) {
            int end = next_byte(row, x, w, 0);
            if (n_runs == cap) {
                Run *grown = PyMem_RawRealloc(runs, sizeof(Run) * cap * 2);
                if (!grown) {
                    oom = 1;
                    break;
                }
                runs = grown;
                cap *= 2;
            }
            runs[n_runs].y = y;
            runs[n_runs].x0 = x;
            runs[n_runs].x1 = end - 1;
            n_runs++;
            x = next_byte(row, end, w, 1);
        }
    }
    if (!oom) {
        parent = PyMem_RawMalloc(sizeof(int32_t) * ((size_t)n_runs + 1));
        comp_of = PyMem_RawMalloc(sizeof(int32_t) * ((size_t)n_runs + 1));
        oom = !parent || !comp_of;
    }
    if (!oom) {
        for (Py_ssize_t r = 0; r < n_runs; r++)
            parent[r] = (int32_t)r;
        /* Runs of row y against the runs of row y - 1: both sorted by column, one merge-like sweep. */
        Py_ssize_t prev_start = 0, prev_end = 0, cur = 0;
        while (cur < n_runs) {
            const int y = runs[cur].y;
            Py_ssize_t row_end = cur;
            while (row_end < n_runs && runs[row_end].y == y)
                row_end++;
            if (prev_end > prev_start && runs[prev_start].y != y - 1)
                prev_start = prev_end; /* the previous row with runs is not the row above */
            Py_ssize_t p = prev_start;
            for (Py_ssize_t r = cur; r < row_end; r++) {
                /* skip runs above that end left of this run's diagonal neighbour */
                while (p < prev_end && runs[p].x1 < runs[r].x0 - 1)
                    p++;
                Py_ssize_t q = p;
                if (q < prev_end && runs[q].x0 <= runs[r].x1 + 1) /* the first run it touches: join it */
                    parent[r] = find_root(parent, (int32_t)q++);
                for (; q < prev_end && runs[q].x0 <= runs[r].x1 + 1; q++)
                    unite(parent, (int32_t)r, (int32_t)q);
            }
            prev_start = cur;
            prev_end = row_end;
            cur = row_end;
        }
        /* Roots in run order: the first run of a component is its root (unite keeps the smaller index). */
        for (Py_ssize_t r = 0; r < n_runs; r++) {
            int32_t root = find_root(parent, (int32_t)r);
            comp_of[r] = root == r ? (int32_t)n_comp++ : comp_of[root];
        }
        comps = PyMem_RawCalloc((size_t)n_comp + 1, sizeof(Comp));
        oom = !comps;
    }
    if (!oom) {
        for (Py_ssize_t c = 0; c < n_comp; c++) {
            comps[c].left = comps[c].top = comps[c].key_row = comps[c].key_col = INT32_MAX;
            comps[c].right = comps[c].bottom = -1;
            comps[c].root = (int32_t)c;
        }
        for (Py_ssize_t r = 0; r < n_runs; r++) {
            Comp *c = comps + comp_of[r];
            const Run *u = runs + r;
            const int64_t len = u->x1 - u->x0 + 1;
            c->area += len;
            c->sum_x += len * ((int64_t)u->x0 + u->x1) / 2; /* x0 + ... + x1; len * (x0 + x1) is even */
            c->sum_y += len * u->y;
            if (u->x0 < c->left)
                c->left = u->x0;
            if (u->x1 > c->right)
                c->right = u->x1;
            if (u->y < c->top)
                c->top = u->y;
            if (u->y > c->bottom)
                c->bottom = u->y;
            const int32_t kr = u->y / 2, kc = u->x0 / 2;
            if (kr < c->key_row || (kr == c->key_row && kc < c->key_col)) {
                c->key_row = kr;
                c->key_col = kc;
            }
        }
        qsort(comps, (size_t)n_comp, sizeof(Comp), comp_order);
    }
    Py_END_ALLOW_THREADS
    if (oom) {
        PyErr_NoMemory();
        goto done;
    }
    /* Packed records (left, top, width, height, area: int32; x, y: float64), the layout of
     * vision.identify.TABLE_DTYPE; a bytearray, so that the table numpy makes of it is writable. */
    const Py_ssize_t rec = 5 * 4 + 2 * 8;
    PyObject *table = PyByteArray_FromStringAndSize(NULL, n_comp * rec);
    if (!table)
        goto done;
    char *out = PyByteArray_AS_STRING(table);
    for (Py_ssize_t c = 0; c < n_comp; c++) {
        const Comp *k = comps + c;
        const int32_t st[5] = {k->left, k->top, k->right - k->left + 1, k->bottom - k->top + 1,
                               (int32_t)k->area};
        const double ce[2] = {(double)k->sum_x / (double)k->area, (double)k->sum_y / (double)k->area};
        memcpy(out + c * rec, st, sizeof st);
        memcpy(out + c * rec + sizeof st, ce, sizeof ce);
    }
    result = table;
done:
    PyMem_RawFree(runs);
    PyMem_RawFree(parent);
    PyMem_RawFree(comp_of);
    PyMem_RawFree(comps);
    PyBuffer_Release(&mb);
    return result;
}

/* block_mean4(src, h, w, out): the mean of each 4x4 block of a uint8 image, rounded half to even, into out
 * (h / 4, w / 4); what cv2.resize(..., INTER_AREA) gives for an exact 4x downscale (same bytes, tested).
 * Column sums of four rows first (uint16, vectorised), then four columns per output pixel. */
static PyObject *block_mean4(PyObject *self, PyObject *args)
{
    Py_buffer sb, ob;
    int h, w;
    if (!PyArg_ParseTuple(args, "y*iiw*", &sb, &h, &w, &ob))
        return NULL;
    PyObject *result = NULL;
    uint16_t *col = NULL;
    if (h < 4 || w < 4 || h % 4 || w % 4 || sb.len != (Py_ssize_t)h * w ||
        ob.len != (Py_ssize_t)(h / 4) * (w / 4)) {
        PyErr_Format(PyExc_ValueError,
                     "block_mean4: %d x %d (%zd bytes) into %zd bytes: need sides divisible by 4", w, h, sb.len,
                     ob.len);
        goto done;
    }
    col = PyMem_RawMalloc(sizeof(uint16_t) * (size_t)w);
    if (!col) {
        PyErr_NoMemory();
        goto done;
    }
    const uint8_t *src = sb.buf;
    uint8_t *out = ob.buf;
    Py_BEGIN_ALLOW_THREADS
    for (int by = 0; by < h / 4; by++) {
        const uint8_t *r0 = src + (Py_ssize_t)(4 * by) * w, *r1 = r0 + w, *r2 = r1 + w, *r3 = r2 + w;
        for (int x = 0; x < w; x++)
            col[x] = (uint16_t)(r0[x] + r1[x] + r2[x] + r3[x]);
        uint8_t *o = out + (Py_ssize_t)by * (w / 4);
        for (int bx = 0; bx < w / 4; bx++) {
            const unsigned t = (unsigned)col[4 * bx] + col[4 * bx + 1] + col[4 * bx + 2] + col[4 * bx + 3];
            /* t / 16 rounded half to even: add 7, plus 1 when the quotient is odd, then shift */
            o[bx] = (uint8_t)((t + 7 + ((t >> 4) & 1)) >> 4);
        }
    }
    Py_END_ALLOW_THREADS
    result = Py_None;
    Py_INCREF(result);
done:
    PyMem_RawFree(col);
    PyBuffer_Release(&sb);
    PyBuffer_Release(&ob);
    return result;
}

/* polar_maps(cx, cy, radius, frac, cos, sin, radius_major, out): the sampling coordinates of polar rays,
 * float32, for cv2.remap. Sample p of ray a of disc i lies at (cx + cos[a] * (frac[p] * radius[i]),
 * cy + sin[a] * (frac[p] * radius[i])), rounded as the float32 numpy expression. out is (2, P, A, n)
 * (radius_major: the rays of all discs side by side for each sample index) or (2, A, n, P) (angle-major:
 * each disc's polar image side by side). cx, cy, radius: float32 (n,); frac (P,); cos, sin (A,). */
static PyObject *polar_maps(PyObject *self, PyObject *args)
{
    Py_buffer xb, yb, rb, fb, cb, sb, ob;
    int radius_major;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*pw*", &xb, &yb, &rb, &fb, &cb, &sb, &radius_major, &ob))
        return NULL;
    PyObject *result = NULL;
    const Py_ssize_t n = rb.len / 4, P = fb.len / 4, A = cb.len / 4;
    /* The output holds 2 n P A floats: compared by division, since the product can overflow Py_ssize_t
     * (and then match a short buffer). */
    const Py_ssize_t pairs = ob.len / 8;
    const int out_ok = (n == 0 || P == 0 || A == 0)
                           ? ob.len == 0
                           : ob.len % 8 == 0 && pairs % n == 0 && pairs / n % P == 0 && pairs / n / P == A;
    if (xb.len != rb.len || yb.len != rb.len || sb.len != cb.len || rb.len % 4 || fb.len % 4 || cb.len % 4 ||
        !out_ok) {
        PyErr_SetString(PyExc_ValueError, "polar_maps: buffer sizes do not match (n,) (P,) (A,) and (2, ...)");
        goto done;
    }
    const float *cx = xb.buf, *cy = yb.buf, *rad = rb.buf, *frac = fb.buf, *cos_t = cb.buf, *sin_t = sb.buf;
    float *mx = ob.buf, *my = mx + n * P * A;
    Py_BEGIN_ALLOW_THREADS
    if (radius_major) {
        for (Py_ssize_t p = 0; p < P; p++)
            for (Py_ssize_t a = 0; a < A; a++) {
                float *ox = mx + (p * A + a) * n, *oy = my + (p * A + a) * n;
                const float c = cos_t[a], s = sin_t[a], f = frac[p];
                for (Py_ssize_t i = 0; i < n; i++) {
                    const float r = f * rad[i];
                    ox[i] = c * r + cx[i];
                    oy[i] = s * r + cy[i];
                }
            }
    } else {
        for (Py_ssize_t a = 0; a < A; a++)
            for (Py_ssize_t i = 0; i < n; i++) {
                float *ox = mx + (a * n + i) * P, *oy = my + (a * n + i) * P;
                const float c = cos_t[a], s = sin_t[a], x = cx[i], y = cy[i], ri = rad[i];
                for (Py_ssize_t p = 0; p < P; p++) {
                    const float r = frac[p] * ri;
                    ox[p] = c * r + x;
                    oy[p] = s * r + y;
                }
            }
    }
    Py_END_ALLOW_THREADS
    result = Py_None;
    Py_INCREF(result);
done:
    PyBuffer_Release(&xb);
    PyBuffer_Release(&yb);
    PyBuffer_Release(&rb);
    PyBuffer_Release(&fb);
    PyBuffer_Release(&cb);
    PyBuffer_Release(&sb);
    PyBuffer_Release(&ob);
    return result;
}

/* forest_leaves(X, n_features, feature, threshold, left, right, missing_left, roots, out): the leaf each row
 * reaches in each tree of a forest whose nodes are stored one tree after another (vision/forest.py). At an
 * inner node a row goes left when its value is <= the threshold (the float32 value compared as a double, as
 * scikit-learn's tree compares it), a NaN where missing_left says, as scikit-learn's _apply_dense; a node
 * whose left child is -1 is a leaf. X: float32 (n, F) C order; feature, left, right: int64 (nodes,), node
 * indices into the whole forest; threshold: float64 (nodes,); missing_left: uint8 (nodes,); roots: int64
 * (T,); out: int64 (n, T). Every child must come after its parent (scikit-learn stores trees depth first),
 * which is checked: every walk ends. */
static PyObject *forest_leaves(PyObject *self, PyObject *args)
{
    Py_buffer xb, fb, tb, lb, rb, mb, rootb, ob;
    int n_features;
    if (!PyArg_ParseTuple(args, "y*iy*y*y*y*y*y*w*", &xb, &n_features, &fb, &tb, &lb, &rb, &mb, &rootb, &ob))
        return NULL;
    PyObject *result = NULL;
    const Py_ssize_t nodes = fb.len / 8, T = rootb.len / 8;
    const Py_ssize_t n = n_features > 0 ? xb.len / (4 * (Py_ssize_t)n_features) : 0;
    if (n_features <= 0 || xb.len != n * n_features * 4 || fb.len != nodes * 8 || tb.len != nodes * 8 ||
        lb.len != nodes * 8 || rb.len != nodes * 8 || mb.len != nodes || rootb.len != T * 8 ||
        (T > 0 && ob.len / 8 / T != n) || ob.len != n * T * 8) {
        PyErr_Format(PyExc_ValueError,
                     "forest_leaves: %d features, %zd nodes, %zd trees: X %zd, feature %zd, threshold %zd, "
                     "left %zd, right %zd, missing_left %zd, out %zd bytes do not match",
                     n_features, nodes, T, xb.len, fb.len, tb.len, lb.len, rb.len, mb.len, ob.len);
        goto done;
    }
    const float *X = xb.buf;
    const int64_t *feature = fb.buf, *left = lb.buf, *right = rb.buf, *roots = rootb.buf;
    const double *threshold = tb.buf;
    const uint8_t *missing_left = mb.buf;
    int64_t *out = ob.buf;
    for (Py_ssize_t k = 0; k < nodes; k++) {
        if (left[k] == -1)
            continue;
        if (!(left[k] > k && left[k] < nodes && right[k] > k && right[k] < nodes && feature[k] >= 0 &&
              feature[k] < n_features)) {
            PyErr_Format(PyExc_ValueError, "forest_leaves: node %zd has children %lld, %lld, feature %lld", k,
                         (long long)left[k], (long long)right[k], (long long)feature[k]);
            goto done;
        }
    }
    for (Py_ssize_t t = 0; t < T; t++) {
        if (!(roots[t] >= 0 && roots[t] < nodes)) {
            PyErr_Format(PyExc_ValueError, "forest_leaves: root %zd is node %lld of %zd", t, (long long)roots[t],
                         nodes);
            goto done;
        }
    }
    Py_BEGIN_ALLOW_THREADS
    /* FOREST_LANES rows walk a tree side by side: their loads do not wait on each other, so the walk is not
     * one chain of dependent reads */
    for (Py_ssize_t t = 0; t < T; t++) {
        for (Py_ssize_t i0 = 0; i0 < n; i0 += FOREST_LANES) {
            const int m = (int)(n - i0 < FOREST_LANES ? n - i0 : FOREST_LANES);
            int64_t k[FOREST_LANES];
            for (int j = 0; j < m; j++)
                k[j] = roots[t];
            int moving = 1;
            while (moving) {
                moving = 0;
                for (int j = 0; j < m; j++) {
                    /* without branches on the data (a leaf stays where it is), so the lanes run in step */
                    const int64_t kj = k[j], l = left[kj], r = right[kj];
                    const float v = X[(i0 + j) * n_features + feature[kj]];
                    const int go_left = isnan(v) ? missing_left[kj] != 0 : (double)v <= threshold[kj];
                    const int64_t next = go_left ? l : r;
                    k[j] = l == -1 ? kj : next;
                    moving |= l != -1;
                }
            }
            for (int j = 0; j < m; j++)
                out[(i0 + j) * T + t] = k[j];
        }
    }
    Py_END_ALLOW_THREADS
    result = Py_None;
    Py_INCREF(result);
done:
    PyBuffer_Release(&xb);
    PyBuffer_Release(&fb);
    PyBuffer_Release(&tb);
    PyBuffer_Release(&lb);
    PyBuffer_Release(&rb);
    PyBuffer_Release(&mb);
    PyBuffer_Release(&rootb);
    PyBuffer_Release(&ob);
    return result;
}


/* ---------------------------------------------------------------------------------- line morphology */

/* o[x] = o[x] | s[x] (is_max) or o[x] & s[x] over n bytes: on 0/1 samples the max and the min. */
static void fold_row(uint8_t *restrict o, const uint8_t *restrict s, Py_ssize_t n, int is_max)
{
    if (is_max)
        for (Py_ssize_t x = 0; x < n; x++)
            o[x] |= s[x];
    else
        for (Py_ssize_t x = 0; x < n; x++)
            o[x] &= s[x];
}

/* dst[i][x] for x in [x0, x1) of row i: the max (min) of src[i'][x'] over the window of half size r
 * (along rows when axis is 0, else along the row), clipped at the image's edges. */
static void clipped(const uint8_t *src, uint8_t *dst, int h, int w, int r, int axis, int is_max, int i, int x0,
                    int x1)
{
    for (int x = x0; x < x1; x++) {
        int c = axis ? x : i, n = axis ? w : h;
        int lo = c - r < 0 ? 0 : c - r, hi = c + r > n - 1 ? n - 1 : c + r;
        const uint8_t *p = axis ? src + (Py_ssize_t)i * w : src + x;
        Py_ssize_t step = axis ? 1 : w;
        uint8_t v = p[lo * step];
        for (int j = lo + 1; j <= hi; j++)
            v = is_max ? (uint8_t)(v | p[j * step]) : (uint8_t)(v & p[j * step]);
        dst[(Py_ssize_t)i * w + x] = v;
    }
}

/* One dilation (is_max) or erosion of the 0/1 image src (h x w, C order) by a line of k pixels (centred)
 * along rows (axis 0) or columns (axis 1) into dst: each output is the max (min) of the samples within
 * k / 2 of it, the window clipped at the image's edges. Where the window is whole, the image is one flat
 * run folded with its shifts (long loops, no per-row overhead); the clipped rows or columns after. */
static void line_pass(const uint8_t *src, uint8_t *dst, int h, int w, int k, int axis, int is_max)
{
    int n = axis ? w : h;
    int r = k / 2;
    if (r > n - 1)
        r = n - 1;
    const Py_ssize_t size = (Py_ssize_t)h * w;
    if (r == 0) {
        memcpy(dst, src, (size_t)size);
        return;
    }
    if (n - 2 * r <= 0) { /* no window is whole */
        for (int i = 0; i < h; i++)
            clipped(src, dst, h, w, r, axis, is_max, i, 0, w);
        return;
    }
    const Py_ssize_t step = axis ? 1 : w;              /* the flat offset of one sample along the axis */
    const Py_ssize_t run = size - 2 * (Py_ssize_t)r * step; /* outputs from r * step on */
    memcpy(dst + r * step, src, (size_t)run);
    for (int d = 1; d <= 2 * r; d++)
        fold_row(dst + r * step, src + d * step, run, is_max);
    if (axis) { /* the first and last r columns of every row: the flat run crossed rows there */
        for (int i = 0; i < h; i++) {
            clipped(src, dst, h, w, r, axis, is_max, i, 0, r);
            clipped(src, dst, h, w, r, axis, is_max, i, w - r, w);
        }
    } else { /* the first and last r rows */
        for (int i = 0; i < r; i++)
            clipped(src, dst, h, w, r, axis, is_max, i, 0, w);
        for (int i = h - r; i < h; i++)
            clipped(src, dst, h, w, r, axis, is_max, i, 0, w);
    }
}

/* line_morph(src, h, w, ops, out): the passes of ops (a tuple of (k, axis, is_max) triples) one after
 * the other, from src into out (both h x w uint8). vision/teeth.py's _window is the array version. */
static PyObject *line_morph(PyObject *self, PyObject *args)
{
    Py_buffer sb, ob;
    int h, w;
    PyObject *ops;
    if (!PyArg_ParseTuple(args, "y*iiO!w*", &sb, &h, &w, &PyTuple_Type, &ops, &ob))
        return NULL;
    PyObject *result = NULL;
    uint8_t *tmp = NULL;
    Py_ssize_t n_ops = PyTuple_GET_SIZE(ops);
    int *spec = NULL;
    if (h < 1 || w < 1 || sb.len != (Py_ssize_t)h * w || ob.len != sb.len) {
        PyErr_Format(PyExc_ValueError, "line_morph: %d x %d from %zd into %zd bytes", w, h, sb.len, ob.len);
        goto done;
    }
    spec = PyMem_RawMalloc(sizeof(int) * 3 * (size_t)(n_ops ? n_ops : 1));
    tmp = PyMem_RawMalloc((size_t)sb.len);
    if (!spec || !tmp) {
        PyErr_NoMemory();
        goto done;
    }
    for (Py_ssize_t i = 0; i < n_ops; i++) {
        PyObject *op = PyTuple_GET_ITEM(ops, i);
        if (!PyArg_ParseTuple(op, "iii", &spec[3 * i], &spec[3 * i + 1], &spec[3 * i + 2]))
            goto done;
        if (spec[3 * i] < 1 || (spec[3 * i + 1] != 0 && spec[3 * i + 1] != 1)) {
            PyErr_SetString(PyExc_ValueError, "line_morph: an op is (k >= 1, axis 0 or 1, is_max)");
            goto done;
        }
    }
    Py_BEGIN_ALLOW_THREADS
    /* the passes alternate between tmp and out, so that the last one writes out and none reads the
     * buffer it writes */
    const uint8_t *cur = sb.buf;
    for (Py_ssize_t i = 0; i < n_ops; i++) {
        uint8_t *dst = ((n_ops - 1 - i) % 2 == 0) ? (uint8_t *)ob.buf : tmp;
        line_pass(cur, dst, h, w, spec[3 * i], spec[3 * i + 1], spec[3 * i + 2]);
        cur = dst;
    }
    if (n_ops == 0)
        memcpy(ob.buf, sb.buf, (size_t)sb.len);
    Py_END_ALLOW_THREADS
    result = Py_None;
    Py_INCREF(result);
done:
    PyMem_RawFree(spec);
    PyMem_RawFree(tmp);
    PyBuffer_Release(&sb);
    PyBuffer_Release(&ob);
    return result;
}

static PyMethodDef methods[] = {
    {"fit_concentric", fit_concentric, METH_VARARGS,
     "Edge search and concentric circle fit of every washer's rays (see vision/identify.py)."},
    {"polar_maps", polar_maps, METH_VARARGS, "Sampling coordinates of polar rays, float32, for cv2.remap."},
    {"block_mean4", block_mean4, METH_VARARGS,
     "Mean of each 4x4 block of a uint8 image, rounded half to even."},
    {"component_table", component_table, METH_VARARGS,
     "Box, area and centroid of the 8-connected components of a mask, from its runs."},
    {"line_morph", line_morph, METH_VARARGS,
     "Dilations and erosions of a 0/1 uint8 image by lines along rows or columns, windows clipped at the edges."},
    {"forest_leaves", forest_leaves, METH_VARARGS,
     "The leaf each row reaches in each tree of a forest stored as flat node arrays (see vision/forest.py)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "vision._kernels",
                                    "Compiled inner loops of the feeder vision.", -1, methods};

PyMODINIT_FUNC PyInit__kernels(void) { return PyModule_Create(&module); }
