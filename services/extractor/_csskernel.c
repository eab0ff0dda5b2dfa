/*
 * The CSS extractor of one scan (services/extractor, A1-A5 of Madhavan & Durrant-Whyte
 * 2004) as one compiled call: segmentation, small-object test, equal-arc resampling,
 * point-reflected ends, Gaussian-derivative convolution at every scale, curvature,
 * extrema, coarse-to-fine tracking, sub-sample localisation, corner refinement and the
 * pole centres. It follows the numpy path of services/extractor/{segment,css,refine,
 * poles,core}.py step by step (that path is the reference; tests check they agree).
 *
 * Why compiled: a real scan has ~10 segments and ~50-100 resampled samples, so the numpy
 * path's cost is the fixed overhead of ~150 numpy calls (about 1-3 us each here), not
 * arithmetic; no batching removes that floor below ~100 us per scan.
 *
 * No numpy C API: arrays come in through the buffer protocol, results go out as bytes.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* fparams layout (float64), set by services/extractor/compiled.py */
enum {
    F_MIN_RANGE, F_MAX_RANGE, F_SEG_ABS, F_SEG_REL, F_SMALL_EXTENT, F_H, F_MIN_KS,
    F_FLOOR, F_GATE, F_FIT_ARC, F_MIN_CROSS, F_RANGE_NOISE, F_BEARING_NOISE, F_LOC_STD, F_SHAPE_SHARE,
    F_SPLIT_CHI2, F_SPLIT_VAR, F_N_F
};
/* iparams layout (int64) */
enum {
    I_NORMALISED, I_RESAMPLE_N, I_MAX_GAP, I_MIN_CURVE, I_SMALL_OBJECTS, I_SMALL_MIN,
    I_REFINE, I_FIT_MAX, I_J_TR, I_N_SCALES, I_P, I_STOP, I_N_I
};

/* refine.SPLIT_FLOOR_M2 */
#define SPLIT_FLOOR_M2 1e-6
#define SEG_GAP 1.0
#define MIN_SAMPLES 5
/* one output record per dominant point (float64): x_m, y_m, range_m, bearing_rad,
 * cov_xx, cov_yy, cov_xy, sigma_identified (NaN for poles), kappa_abs, segment_id,
 * kind (0 corner, 1 point), s */
#define RECORD_FIELDS 12

typedef struct {
    double *d;
    Py_ssize_t n, cap;
} dbuf;

static int dpush(dbuf *b, double v) {
    if (b->n == b->cap) {
        Py_ssize_t nc = b->cap ? 2 * b->cap : 64;
        double *nd = (double *)realloc(b->d, (size_t)nc * sizeof(double));
        if (!nd) return -1;
        b->d = nd;
        b->cap = nc;
    }
    b->d[b->n++] = v;
    return 0;
}

/* first index i in [0, n) with a[i] >= v (numpy searchsorted side="left") */
static Py_ssize_t lower_bound(const double *a, Py_ssize_t n, double v) {
    Py_ssize_t lo = 0, hi = n;
    while (lo < hi) {
        Py_ssize_t mid = (lo + hi) / 2;
        if (a[mid] < v) lo = mid + 1; else hi = mid;
    }
    return lo;
}

/* first index i with a[i] > v (side="right") */
static Py_ssize_t upper_bound(const double *a, Py_ssize_t n, double v) {
    Py_ssize_t lo = 0, hi = n;
    while (lo < hi) {
        Py_ssize_t mid = (lo + hi) / 2;
        if (a[mid] <= v) lo = mid + 1; else hi = mid;
    }
    return lo;
}

/* numpy.interp(q, xp, fp) for q inside [xp[0], xp[n-1]] (callers stay inside) */
static double interp(double q, const double *xp, const double *fp, Py_ssize_t n) {
    if (q <= xp[0]) return fp[0];
    if (q >= xp[n - 1]) return fp[n - 1];
    Py_ssize_t j = upper_bound(xp, n, q) - 1;
    double slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j]);
    double r = slope * (q - xp[j]) + fp[j];
    if (isnan(r)) {
        r = slope * (q - xp[j + 1]) + fp[j + 1];
        if (isnan(r) && fp[j] == fp[j + 1]) r = fp[j];
    }
    return r;
}

/* total-least-squares line through points lo..hi-1 relative to (x0, y0) */
static void tls(const double *x, const double *y, Py_ssize_t lo, Py_ssize_t hi, double x0, double y0,
                double *mx, double *my, double *ux, double *uy) {
    double sx = 0, sy = 0, sxx = 0, syy = 0, sxy = 0;
    for (Py_ssize_t i = lo; i < hi; i++) {
        double dx = x[i] - x0, dy = y[i] - y0;
        sx += dx; sy += dy; sxx += dx * dx; syy += dy * dy; sxy += dx * dy;
    }
    double n = (double)(hi - lo);
    *mx = sx / n;
    *my = sy / n;
    double th = 0.5 * atan2(2.0 * (sxy / n - *mx * *my), (sxx / n - *mx * *mx) - (syy / n - *my * *my));
    *ux = cos(th);
    *uy = sin(th);
}

/* refine._sse: squared perpendicular residuals of the TLS line through points lo..hi-1 */
static double tls_sse(const double *x, const double *y, Py_ssize_t lo, Py_ssize_t hi, double x0, double y0) {
    Py_ssize_t k = hi - lo;
    if (k < 3) return 0.0;
    double sx = 0, sy = 0, sxx = 0, syy = 0, sxy = 0;
    for (Py_ssize_t i = lo; i < hi; i++) {
        double dx = x[i] - x0, dy = y[i] - y0;
        sx += dx; sy += dy; sxx += dx * dx; syy += dy * dy; sxy += dx * dy;
    }
    double n = (double)k, mx = sx / n, my = sy / n;
    double a = sxx / n - mx * mx, b = syy / n - my * my, c = sxy / n - mx * my;
    double lam = 0.5 * (a + b) - sqrt(0.25 * (a - b) * (a - b) + c * c);
    return n * (lam > 0.0 ? lam : 0.0);
}

/* refine.split_side: the fit window [*lo, *hi) ended at a bend (inner end at hi if inner_hi);
 * chi2 = split_threshold(p) (0: never split), var_min = corner_fit_noise_m^2 */
static void split_side(const double *x, const double *y, Py_ssize_t *lo, Py_ssize_t *hi, int inner_hi,
                       double x0, double y0, double chi2, double var_min) {
    if (chi2 <= 0.0) return;
    while (*hi - *lo >= 4) {
        Py_ssize_t k = *hi - *lo, bb = 0;
        double one = tls_sse(x, y, *lo, *hi, x0, y0), best = one;
        for (Py_ssize_t b = 2; b < k - 1; b++) {
            Py_ssize_t mid = inner_hi ? *hi - b : *lo + b;
            double t = tls_sse(x, y, *lo, mid, x0, y0) + tls_sse(x, y, mid, *hi, x0, y0);
            if (t < best) { best = t; bb = b; }
        }
        double var = k > 4 ? best / (double)(k - 4) : 0.0;
        double floor = (double)k * SPLIT_FLOOR_M2, allowed = chi2 * (var > var_min ? var : var_min);
        if (bb == 0 || one - best <= (floor > allowed ? floor : allowed)) break;
        if (inner_hi) *lo = *hi - bb; else *hi = *lo + bb;
    }
}

/* refine.refine_one */
static void refine_one(const double *x, const double *y, const double *cum, Py_ssize_t m, Py_ssize_t start,
                       Py_ssize_t end, double q, double *px, double *py, const double *fp, const int64_t *ip) {
    Py_ssize_t j = lower_bound(cum, m, q);
    if (j < start) j = start;
    if (j > end - 1) j = end - 1;
    Py_ssize_t jl = j - 1 > start ? j - 1 : start;
    Py_ssize_t c = fabs(cum[jl] - q) < fabs(cum[j] - q) ? jl : j;
    Py_ssize_t kmax = (Py_ssize_t)ip[I_FIT_MAX];
    double cc = cum[c], arc = fp[F_FIT_ARC];
    Py_ssize_t lo_b = lower_bound(cum, m, cc - arc), hi_b = lower_bound(cum, m, cc + arc);
    Py_ssize_t a_lo = lo_b < c - 2 ? lo_b : c - 2;
    if (a_lo < c - kmax) a_lo = c - kmax;
    if (a_lo < start) a_lo = start;
    Py_ssize_t b_hi = hi_b > c + 3 ? hi_b : c + 3;
    if (b_hi > c + kmax + 1) b_hi = c + kmax + 1;
    if (b_hi > end) b_hi = end;
    if (c - a_lo < 2 || b_hi - (c + 1) < 2) return;
    double x0 = x[c], y0 = y[c];
    double ax, ay, adx, ady, bx, by, bdx, bdy;
    Py_ssize_t al = a_lo, ah = c, bl = c + 1, bh = b_hi;
    split_side(x, y, &al, &ah, 1, x0, y0, fp[F_SPLIT_CHI2], fp[F_SPLIT_VAR]);
    split_side(x, y, &bl, &bh, 0, x0, y0, fp[F_SPLIT_CHI2], fp[F_SPLIT_VAR]);
    tls(x, y, al, ah, x0, y0, &ax, &ay, &adx, &ady);
    tls(x, y, bl, bh, x0, y0, &bx, &by, &bdx, &bdy);
    double cross = adx * bdy - ady * bdx;
    if (fabs(cross) < fp[F_MIN_CROSS]) return;
    double t = ((bx - ax) * bdy - (by - ay) * bdx) / cross;
    double ex = ax + t * adx, ey = ay + t * ady;
    Py_ssize_t cl = c - 1 > start ? c - 1 : start, cr = c + 1 < end - 1 ? c + 1 : end - 1;
    double r1 = cc - cum[cl], r2 = cum[cr] - cc;
    double reach = (r1 > r2 ? r1 : r2) + 0.05;
    if (ex * ex + ey * ey > reach * reach) return;
    *px = ex + x0;
    *py = ey + y0;
}

/* poles._centre_range: mean far root of the circle equation for half-angle alpha */
static double centre_range(const double *r, const double *th, Py_ssize_t n, double psi, double alpha) {
    double ca = cos(alpha), ca2 = ca * ca, total = 0.0;
    for (Py_ssize_t i = 0; i < n; i++) {
        double cp = cos(th[i] - psi), d = cp * cp - ca2;
        total += r[i] * (cp + sqrt(d > 0.0 ? d : 0.0)) / ca2;
    }
    return total / (double)n;
}

#define AMBIGUITY_NODES 8 /* poles.AMBIGUITY_NODES */

/* poles.circle_centre and poles.radius_ambiguity_std_m; th are the bearings, r the ranges
 * (increasing bearing) */
static void circle_centre(const double *r, const double *th, Py_ssize_t n, double spacing, double *rng,
                          double *brg, double *radius, double *ambiguity) {
    double psi = 0.5 * (th[0] + th[n - 1]);
    double alpha = 0.5 * (th[n - 1] - th[0] + spacing);
    double d0 = centre_range(r, th, n, psi, alpha), acc = 0.0;
    for (int k = 0; k < AMBIGUITY_NODES; k++) {
        double t = (k + 0.5) / AMBIGUITY_NODES - 0.5;
        double dk = centre_range(r, th, n, psi, alpha + spacing * t) - d0;
        acc += dk * dk;
    }
    *rng = d0;
    *brg = psi;
    *radius = d0 * sin(alpha);
    *ambiguity = sqrt(acc / AMBIGUITY_NODES);
}

/* A3/A4 for every curve segment and scale: |kappa| (T, S) from the padded x, y (see
 * extract_scan). Compiled twice (AVX2 and baseline x86-64), chosen when the module loads. */
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
__attribute__((target_clones("avx2", "default")))
#endif
static void convolve(const double *restrict bank, Py_ssize_t S, Py_ssize_t P, const double *restrict pad, Py_ssize_t npad,
                     const Py_ssize_t *rn, const Py_ssize_t *roff, Py_ssize_t nk, double *restrict kabs, double *restrict X1,
                     double *restrict Y1, double *restrict X2, double *restrict Y2, int with_curvature) {
    for (Py_ssize_t c = 0; c < nk; c++) {
        Py_ssize_t n = rn[c];
        const double *px = pad + roff[c] + 2 * P * c + P; /* sample 0 of the segment */
        const double *py = px + npad;
        for (Py_ssize_t j = 0; j < S; j++) {
            Py_ssize_t pj = 0;
            for (Py_ssize_t d = P; d >= 1; d--)
                if (bank[(P + d) * 2 * S + j] != 0.0 || bank[(P + d) * 2 * S + S + j] != 0.0) { pj = d; break; }
            double g20 = bank[P * 2 * S + S + j];
            for (Py_ssize_t t = 0; t < n; t++) {
                X1[t] = 0.0;
                Y1[t] = 0.0;
                X2[t] = g20 * px[t];
                Y2[t] = g20 * py[t];
            }
            for (Py_ssize_t d = 1; d <= pj; d++) {
                double g1 = bank[(P + d) * 2 * S + j], g2 = bank[(P + d) * 2 * S + S + j];
                const double *xp = px + d, *xm = px - d, *yp = py + d, *ym = py - d;
                for (Py_ssize_t t = 0; t < n; t++) {
                    X1[t] += g1 * (xp[t] - xm[t]);
                    Y1[t] += g1 * (yp[t] - ym[t]);
                    X2[t] += g2 * (xp[t] + xm[t]);
                    Y2[t] += g2 * (yp[t] + ym[t]);
                }
            }
            double *kout = kabs + roff[c] * S + j;
            for (Py_ssize_t t = 0; t < n && with_curvature; t++) {
                double sp2 = X1[t] * X1[t] + Y1[t] * Y1[t];
                double k = fabs(X1[t] * Y2[t] - Y1[t] * X2[t]) / (sp2 * sqrt(sp2));
                kout[t * S] = isfinite(k) ? k : 0.0;
            }
        }
    }
}

/* refine.covariance_one: polar range/bearing noise plus an isotropic extra std (m) */
/* refine.covariance_one: extra_along (>= extra) along the ray, extra across it */
static int push_point(dbuf *out, double x, double y, double rng, double brg, double extra, double extra_along,
                      double sigma, double kappa, double seg, double kind, double s, const double *fp) {
    double cb = cos(brg), sb = sin(brg), e2 = extra * extra;
    double sr2 = fp[F_RANGE_NOISE] * fp[F_RANGE_NOISE] + extra_along * extra_along - e2;
    double sbr = rng * fp[F_BEARING_NOISE], sb2 = sbr * sbr;
    double rec[RECORD_FIELDS] = {x, y, rng, brg, cb * cb * sr2 + sb * sb * sb2 + e2, sb * sb * sr2 + cb * cb * sb2 + e2,
                                 cb * sb * (sr2 - sb2), sigma, kappa, seg, kind, s};
    for (int i = 0; i < RECORD_FIELDS; i++)
        if (dpush(out, rec[i])) return -1;
    return 0;
}

typedef struct {
    Py_ssize_t pos, seg;
} track_t;

static PyObject *extract_scan(PyObject *self, PyObject *args) {
    Py_buffer br, ba, bf, bi, bbank, bsig, bsigs, bmarg;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*y*y*", &br, &ba, &bf, &bi, &bbank, &bsig, &bsigs, &bmarg))
        return NULL;
    const double *ranges = (const double *)br.buf, *angles = (const double *)ba.buf;
    const double *fp = (const double *)bf.buf, *sig = (const double *)bsig.buf;
    const double *sigs = (const double *)bsigs.buf, *margin = (const double *)bmarg.buf;
    const double *bank = (const double *)bbank.buf;
    const int64_t *ip = (const int64_t *)bi.buf;
    if (bf.len != F_N_F * (Py_ssize_t)sizeof(double) || bi.len != I_N_I * (Py_ssize_t)sizeof(int64_t)) {
        PyBuffer_Release(&br); PyBuffer_Release(&ba); PyBuffer_Release(&bf); PyBuffer_Release(&bi);
        PyBuffer_Release(&bbank); PyBuffer_Release(&bsig); PyBuffer_Release(&bsigs); PyBuffer_Release(&bmarg);
        PyErr_SetString(PyExc_ValueError, "_csskernel: parameter layout differs from compiled.py's (rebuild: pip install -e .)");
        return NULL;
    }
    Py_ssize_t nb = br.len / (Py_ssize_t)sizeof(double);
    Py_ssize_t S = (Py_ssize_t)ip[I_N_SCALES], P = (Py_ssize_t)ip[I_P];
    PyObject *result = NULL;
    int normalised = (int)ip[I_NORMALISED];
    /* bench only: stop after stage 1 segment, 2 resample, 3 convolve, 4 curvature, 5 extrema,
     * 6 track, 7 refine (localisation and refinement); 0 runs everything */
    int stop = (int)ip[I_STOP];

    /* all scratch in one block: sized by the scan */
    Py_ssize_t *beam = NULL, *starts = NULL, *ends = NULL, *cstart = NULL, *rn = NULL, *roff = NULL;
    double *x = NULL, *y = NULL, *r = NULL, *b = NULL, *cum = NULL, *rlen = NULL, *rstep = NULL, *ru0 = NULL;
    double *rx = NULL, *ry = NULL, *pad = NULL, *kabs = NULL;
    unsigned char *ext = NULL, *strong = NULL;
    Py_ssize_t *epos = NULL, *ebound = NULL, *seg_of = NULL, *local = NULL, *small = NULL;
    track_t *tracks = NULL;
    int *ident = NULL, *claimed = NULL;
    dbuf corners = {0};
    Py_ssize_t nseg = 0;

    beam = malloc((size_t)(nb + 1) * sizeof(Py_ssize_t));
    x = malloc((size_t)(nb + 1) * sizeof(double));
    y = malloc((size_t)(nb + 1) * sizeof(double));
    r = malloc((size_t)(nb + 1) * sizeof(double));
    b = malloc((size_t)(nb + 1) * sizeof(double));
    cum = malloc((size_t)(nb + 1) * sizeof(double));
    starts = malloc((size_t)(nb + 1) * sizeof(Py_ssize_t));
    ends = malloc((size_t)(nb + 1) * sizeof(Py_ssize_t));
    if (!beam || !x || !y || !r || !b || !cum || !starts || !ends) goto nomem;

    for (Py_ssize_t i = 0; i < nb; i++) {
        if (!isfinite(angles[i])) {
            nseg = -1; /* the caller raises ExtractorError */
            goto finish;
        }
    }
    /* A1: valid beams and segments */
    Py_ssize_t m = 0;
    double lo_ok = fp[F_MIN_RANGE], hi_ok = fp[F_MAX_RANGE];
    for (Py_ssize_t i = 0; i < nb; i++) {
        double ri = ranges[i];
        if (ri >= lo_ok && ri < hi_ok && (lo_ok > 0.0 || ri > 0.0)) {
            beam[m] = i;
            r[m] = ri;
            b[m] = angles[i];
            x[m] = ri * cos(angles[i]);
            y[m] = ri * sin(angles[i]);
            m++;
        }
    }
    if (m > 0) {
        starts[0] = 0;
        nseg = 1;
        cum[0] = 0.0;
        for (Py_ssize_t i = 1; i < m; i++) {
            double dx = x[i] - x[i - 1], dy = y[i] - y[i - 1];
            double step = sqrt(dx * dx + dy * dy);
            double rmin = r[i] < r[i - 1] ? r[i] : r[i - 1];
            int brk = (beam[i] - beam[i - 1] - 1 > ip[I_MAX_GAP]) || (step > fp[F_SEG_ABS] + fp[F_SEG_REL] * rmin);
            if (brk) {
                ends[nseg - 1] = i;
                starts[nseg++] = i;
                cum[i] = cum[i - 1] + SEG_GAP;
            } else {
                cum[i] = cum[i - 1] + step;
            }
        }
        ends[nseg - 1] = m;
    }

    /* small objects and curve segments */
    cstart = malloc((size_t)(nseg + 1) * sizeof(Py_ssize_t));
    small = malloc((size_t)(nseg + 1) * sizeof(Py_ssize_t));
    if (!cstart || !small) goto nomem;
    Py_ssize_t ncurve = 0, nsmall = 0;
    for (Py_ssize_t k = 0; k < nseg; k++) {
        Py_ssize_t st = starts[k], en = ends[k], np_ = en - st;
        int is_small = 0;
        if (ip[I_SMALL_OBJECTS]) {
            double x0 = x[st], x1 = x[st], y0 = y[st], y1 = y[st];
            for (Py_ssize_t i = st + 1; i < en; i++) {
                if (x[i] < x0) x0 = x[i];
                if (x[i] > x1) x1 = x[i];
                if (y[i] < y0) y0 = y[i];
                if (y[i] > y1) y1 = y[i];
            }
            double dx = x1 - x0, dy = y1 - y0;
            is_small = sqrt(dx * dx + dy * dy) <= fp[F_SMALL_EXTENT] && np_ >= ip[I_SMALL_MIN];
        }
        if (is_small) small[nsmall++] = k;
        else if (np_ >= ip[I_MIN_CURVE]) cstart[ncurve++] = k;
    }

    if (stop == 1) goto finish;
    /* A2/A3: resample the curve segments at equal arc length */
    rn = malloc((size_t)(ncurve + 1) * sizeof(Py_ssize_t));
    roff = malloc((size_t)(ncurve + 1) * sizeof(Py_ssize_t));
    rlen = malloc((size_t)(ncurve + 1) * sizeof(double));
    rstep = malloc((size_t)(ncurve + 1) * sizeof(double));
    ru0 = malloc((size_t)(ncurve + 1) * sizeof(double));
    if (!rn || !roff || !rlen || !rstep || !ru0) { goto nomem; }
    Py_ssize_t nk = 0, T = 0;
    for (Py_ssize_t c = 0; c < ncurve; c++) {
        Py_ssize_t k = cstart[c];
        double c0 = cum[starts[k]], length = cum[ends[k] - 1] - c0, h, u0;
        Py_ssize_t n;
        if (!normalised) {
            h = fp[F_H];
            n = (Py_ssize_t)floor(length / h + 1e-9) + 1;
            u0 = 0.5 * (length - (double)(n - 1) * h);
        } else {
            n = (Py_ssize_t)ip[I_RESAMPLE_N];
            h = length / (double)(n - 1);
            u0 = 0.0;
        }
        if (n < MIN_SAMPLES || !(length > 0)) continue;
        cstart[nk] = k;
        rn[nk] = n;
        roff[nk] = T;
        rlen[nk] = length;
        rstep[nk] = h;
        ru0[nk] = u0;
        T += n;
        nk++;
    }
    Py_ssize_t npad = T + 2 * P * nk;
    rx = malloc((size_t)(T + 1) * sizeof(double));
    ry = malloc((size_t)(T + 1) * sizeof(double));
    pad = malloc((size_t)(2 * npad + 1) * sizeof(double));
    kabs = malloc((size_t)(T * S + 1) * sizeof(double));
    ext = calloc((size_t)(T * S + 1), 1);
    strong = calloc((size_t)(T * S + 1), 1);
    seg_of = malloc((size_t)(T + 1) * sizeof(Py_ssize_t));
    local = malloc((size_t)(T + 1) * sizeof(Py_ssize_t));
    if (!rx || !ry || !pad || !kabs || !ext || !strong || !seg_of || !local) { goto nomem; }
    for (Py_ssize_t c = 0; c < nk; c++) {
        Py_ssize_t k = cstart[c], st = starts[k], en = ends[k];
        double base = cum[st] + ru0[c];
        for (Py_ssize_t i = 0; i < rn[c]; i++) {
            double q = base + (double)i * rstep[c];
            Py_ssize_t t = roff[c] + i;
            rx[t] = interp(q, cum + st, x + st, en - st);
            ry[t] = interp(q, cum + st, y + st, en - st);
            seg_of[t] = c;
            local[t] = i;
        }
    }
    /* point-reflected padding (css._pad_pattern), x then y per segment */
    Py_ssize_t po = 0;
    for (Py_ssize_t c = 0; c < nk; c++) {
        Py_ssize_t n = rn[c], o = roff[c], per = 2 * (n - 1);
        for (Py_ssize_t kk = -P; kk < n + P; kk++) {
            Py_ssize_t q = kk >= 0 ? kk / per : -((-kk + per - 1) / per);
            Py_ssize_t rr = kk - q * per;
            int mirror = rr > n - 1;
            Py_ssize_t src = mirror ? per - rr : rr;
            double sign = mirror ? -1.0 : 1.0, c_last = (mirror ? 2.0 : 0.0) + 2.0 * (double)q,
                   c_first = -2.0 * (double)q;
            pad[po] = sign * rx[o + src] + c_last * rx[o + n - 1] + c_first * rx[o];
            pad[npad + po] = sign * ry[o + src] + c_last * ry[o + n - 1] + c_first * ry[o];
            po++;
        }
    }
    if (stop == 2) goto finish;
    /* A3/A4: derivatives by the kernel bank, curvature, |kappa|. g' is odd and g'' even
     * about the window centre, so each pair of taps +-d is one multiply per output; the
     * loops run over the samples of a segment (contiguous, vectorised by the compiler). */
    {
        Py_ssize_t nmax = 1;
        for (Py_ssize_t c = 0; c < nk; c++)
            if (rn[c] > nmax) nmax = rn[c];
        double *acc = malloc((size_t)(4 * nmax) * sizeof(double));
        if (!acc) { goto nomem; }
        double *X1 = acc, *Y1 = acc + nmax, *X2 = acc + 2 * nmax, *Y2 = acc + 3 * nmax;
        convolve(bank, S, P, pad, npad, rn, roff, nk, kabs, X1, Y1, X2, Y2, stop != 3);
        free(acc);
    }
    if (stop == 3 || stop == 4) goto finish;
    /* extrema (css.kappa_extrema) */
    for (Py_ssize_t t = 0; t < T; t++) {
        Py_ssize_t c = seg_of[t], edge = local[t] < rn[c] - 1 - local[t] ? local[t] : rn[c] - 1 - local[t];
        for (Py_ssize_t j = 0; j < S; j++) {
            double k = kabs[t * S + j];
            double ks = k * (normalised ? rlen[c] * sig[j] : sig[j]);
            strong[t * S + j] = ks >= fp[F_MIN_KS];
            if (t < 2 || t >= T - 2) continue;
            double nb1 = kabs[(t - 1) * S + j], nb2 = kabs[(t + 1) * S + j];
            double nb3 = kabs[(t - 2) * S + j], nb4 = kabs[(t + 2) * S + j];
            double mx = nb1 > nb2 ? nb1 : nb2;
            if (nb3 > mx) mx = nb3;
            if (nb4 > mx) mx = nb4;
            ext[t * S + j] = k > mx && ks >= fp[F_FLOOR] && (double)edge >= margin[j];
        }
    }
    if (stop == 5) goto finish;
    /* A5: tracking (css.track) */
    Py_ssize_t ne = 0;
    for (Py_ssize_t i = 0; i < T * S; i++) ne += ext[i];
    epos = malloc((size_t)(ne + 1) * sizeof(Py_ssize_t));
    ebound = malloc((size_t)(S + 1) * sizeof(Py_ssize_t));
    tracks = malloc((size_t)(ne + 1) * sizeof(track_t));
    ident = malloc((size_t)(ne + 1) * sizeof(int));
    claimed = calloc((size_t)(ne + 1), sizeof(int));
    if (!epos || !ebound || !tracks || !ident || !claimed) { goto nomem; }
    {
        Py_ssize_t e = 0;
        for (Py_ssize_t j = 0; j < S; j++) {
            ebound[j] = e;
            for (Py_ssize_t t = 0; t < T; t++)
                if (ext[t * S + j]) epos[e++] = t;
        }
        ebound[S] = e;
    }
    Py_ssize_t ntr = 0, top = S - 1, jtr = (Py_ssize_t)ip[I_J_TR];
    for (Py_ssize_t e = ebound[top]; e < ebound[top + 1]; e++) {
        if (strong[epos[e] * S + top]) {
            tracks[ntr].pos = epos[e];
            tracks[ntr].seg = seg_of[epos[e]];
            ident[ntr++] = (int)top;
        }
    }
    for (Py_ssize_t j = top - 1; j >= 0; j--) {
        Py_ssize_t lo = ebound[j], hi = ebound[j + 1];
        if (lo == hi) continue;
        double gate = fp[F_GATE] * sigs[j + 1];
        if (gate < 2.0) gate = 2.0;
        for (Py_ssize_t e = lo; e < hi; e++) claimed[e] = 0;
        for (Py_ssize_t k = 0; k < ntr; k++) {
            double p = (double)tracks[k].pos;
            Py_ssize_t best = -1;
            double best_k = -1.0;
            /* bisect_left(e, p - gate) on the scale's sorted positions */
            Py_ssize_t a = lo, z = hi;
            while (a < z) {
                Py_ssize_t mid = (a + z) / 2;
                if ((double)epos[mid] < p - gate) a = mid + 1; else z = mid;
            }
            for (Py_ssize_t i = a; i < hi && (double)epos[i] <= p + gate; i++) {
                double kv = kabs[epos[i] * S + j];
                if (seg_of[epos[i]] == tracks[k].seg && kv > best_k) {
                    best = i;
                    best_k = kv;
                }
            }
            if (best >= 0) {
                tracks[k].pos = epos[best];
                claimed[best] = 1;
            }
        }
        if (j >= jtr) {
            for (Py_ssize_t e = lo; e < hi; e++) {
                if (strong[epos[e] * S + j] && !claimed[e]) {
                    tracks[ntr].pos = epos[e];
                    tracks[ntr].seg = seg_of[epos[e]];
                    ident[ntr++] = (int)j;
                }
            }
        }
    }
    if (stop == 6) goto finish;
    /* merge tracks ending on one sample (coarsest identification), sorted by position */
    {
        int *best_at = malloc((size_t)(T + 1) * sizeof(int));
        if (!best_at) { goto nomem; }
        for (Py_ssize_t t = 0; t < T; t++) best_at[t] = -1;
        for (Py_ssize_t k = 0; k < ntr; k++)
            if (best_at[tracks[k].pos] < ident[k]) best_at[tracks[k].pos] = ident[k];
        for (Py_ssize_t pos = 0; pos < T; pos++) {
            if (best_at[pos] < 0) continue;
            Py_ssize_t c = seg_of[pos], k = cstart[c];
            double a0 = kabs[(pos - 1) * S], a1 = kabs[pos * S], a2 = kabs[(pos + 1) * S];
            double den = a0 - 2.0 * a1 + a2, delta = 0.0;
            if (den < 0.0) {
                delta = 0.5 * (a0 - a2) / den;
                if (delta < -0.5) delta = -0.5;
                if (delta > 0.5) delta = 0.5;
            }
            double length = rlen[c];
            double u = ru0[c] + ((double)local[pos] + delta) * rstep[c];
            Py_ssize_t st = starts[k], en = ends[k];
            double q = cum[st] + u;
            Py_ssize_t jj = upper_bound(cum, m, q);
            if (jj < st + 1) jj = st + 1;
            if (jj > en - 1) jj = en - 1;
            double cc0 = cum[jj - 1], cc1 = cum[jj];
            double w = cc1 > cc0 ? (q - cc0) / (cc1 - cc0) : 0.0;
            double px = x[jj - 1] + w * (x[jj] - x[jj - 1]);
            double py = y[jj - 1] + w * (y[jj] - y[jj - 1]);
            if (ip[I_REFINE]) refine_one(x, y, cum, m, st, en, q, &px, &py, fp, ip);
            double loc = fp[F_LOC_STD] * sig[0] * (normalised ? length : 1.0);
            if (push_point(&corners, px, py, hypot(px, py), atan2(py, px), loc, loc, sig[best_at[pos]], a1, (double)k, 0.0,
                           u / length, fp)) {
                free(best_at);
                goto nomem;
            }
        }
        free(best_at);
    }
    if (stop == 7) goto finish;
    /* poles (core._small_points) */
    for (Py_ssize_t s = 0; s < nsmall; s++) {
        Py_ssize_t k = small[s], st = starts[k], en = ends[k];
        double near = r[st];
        for (Py_ssize_t i = st + 1; i < en; i++)
            if (r[i] < near) near = r[i];
        Py_ssize_t b0 = beam[st], b1 = beam[en - 1];
        if (b0 < 1 || b1 + 1 >= nb) continue;
        int free_ = 1;
        Py_ssize_t nbrs[2] = {b0 - 1, b1 + 1};
        for (int q = 0; q < 2; q++) {
            double rb = ranges[nbrs[q]];
            if (lo_ok <= rb && rb < hi_ok && rb > 0.0 && rb <= near) { free_ = 0; break; }
        }
        if (!free_) continue;
        Py_ssize_t n = en - st;
        double rng, brg, spacing, radius, ambiguity;
        double th0 = angles[b0 - 1], th_first = angles[b0], th_last = angles[b1], th1 = angles[b1 + 1];
        if (th1 < th0) {
            double *rr = malloc((size_t)n * sizeof(double)), *bb = malloc((size_t)n * sizeof(double));
            if (!rr || !bb) { free(rr); free(bb); goto nomem; }
            for (Py_ssize_t i = 0; i < n; i++) {
                rr[i] = r[en - 1 - i];
                bb[i] = b[en - 1 - i];
            }
            spacing = 0.5 * (th_last - th1 + th0 - th_first);
            circle_centre(rr, bb, n, spacing, &rng, &brg, &radius, &ambiguity);
            free(rr);
            free(bb);
        } else {
            spacing = 0.5 * (th_first - th0 + th1 - th_last);
            circle_centre(r + st, b + st, n, spacing, &rng, &brg, &radius, &ambiguity);
        }
        /* poles.pole_extra_std_m: beam-grid quantisation (along the ray: or the radius
         * ambiguity, the larger) and the shape term */
        double qz = rng * spacing / sqrt(12.0), shp = fp[F_SHAPE_SHARE] * (radius > 0.0 ? radius : 0.0);
        double qa = ambiguity > qz ? ambiguity : qz;
        if (push_point(&corners, rng * cos(brg), rng * sin(brg), rng, brg, sqrt(qz * qz + shp * shp),
                       sqrt(qa * qa + shp * shp), NAN, 0.0,
                       (double)k, 1.0, 0.5, fp))
            goto nomem;
    }
finish:
    result = Py_BuildValue("(ny#)", nseg, corners.d ? (const char *)corners.d : "",
                           corners.n * (Py_ssize_t)sizeof(double));
    goto done;
nomem:
    PyErr_NoMemory();
done:
    free(beam); free(x); free(y); free(r); free(b); free(cum); free(starts); free(ends); free(cstart);
    free(rn); free(roff); free(rlen); free(rstep); free(ru0); free(rx); free(ry); free(pad); free(kabs);
    free(ext); free(strong); free(epos); free(ebound); free(tracks); free(ident); free(claimed);
    free(seg_of); free(local); free(corners.d); free(small);
    PyBuffer_Release(&br); PyBuffer_Release(&ba); PyBuffer_Release(&bf); PyBuffer_Release(&bi);
    PyBuffer_Release(&bbank); PyBuffer_Release(&bsig); PyBuffer_Release(&bsigs); PyBuffer_Release(&bmarg);
    return result;
}

static PyMethodDef methods[] = {
    {"extract_scan", extract_scan, METH_VARARGS,
     "extract_scan(ranges, angles, fparams, iparams, bank, sigmas, sigma_samples, margins) -> "
     "(n_segments or -1 for a non-finite angle, records bytes (K*12 float64))"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_csskernel", "Compiled CSS extractor kernel.", -1,
                                    methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__csskernel(void) { return PyModule_Create(&module); }
