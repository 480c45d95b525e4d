/* The explicit method's q <= 2 path (abnet/qp/_explicit.py) as one loop over the batch.
 *
 * Same selection, solve, refinement, verification and backward pass as _forward_small (m >= 2)
 * and ExplicitQP's single-row branch (m = 1), with the same formulas, tolerances, candidate
 * order and tie-breaking (the first candidate of largest score); equal to rounding (see
 * _native.py). The tensor version dispatches ~100 small operations per call; here a QP costs a
 * few hundred flops and no dispatch. Compiled and loaded by _native.py; every input is a
 * contiguous, batch-first float64 array.
 *
 * Per sample the selected set is stored as two row indices (m marks an empty slot), the
 * multipliers of its rows, and (c, det, s0, s1): the cosine of its two rows in the metric of
 * H^-1, 1 - c^2 (clamped as in the selection), and 1/|a_j| of each row (0 in an empty slot).
 */

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define BIG 1e140
#define HUGE_SCORE 1e300

typedef struct {
    double kkt_tol, primal_tol, hadamard_tol, tiny;
} tolerances;

/* y = M x for a symmetric q x q matrix M (row-major), or y = x when M is NULL. */
static void apply(const double *M, const double *x, double *y, int64_t q) {
    if (M == NULL) {
        for (int64_t i = 0; i < q; i++) y[i] = x[i];
        return;
    }
    for (int64_t j = 0; j < q; j++) {
        double acc = 0.0;
        for (int64_t i = 0; i < q; i++) acc += x[i] * M[i * q + j];
        y[j] = acc;
    }
}

static double dot(const double *x, const double *y, int64_t q) {
    double acc = 0.0;
    for (int64_t i = 0; i < q; i++) acc += x[i] * y[i];
    return acc;
}

/* Whether u is primal feasible row by row, and how many rows bind (as _primal_ok). */
static int64_t binding_rows(const double *A, const double *b, const double *u, const double *u0,
                            int64_t m, int64_t q, double tol, int *ok) {
    double size = sqrt(dot(u, u, q)) + sqrt(dot(u0, u0, q));
    int64_t binding = 0;
    *ok = 1;
    for (int64_t j = 0; j < m; j++) {
        const double *a = A + j * q;
        double slack = dot(a, u, q) - b[j];
        double scale = (fabs(b[j]) + sqrt(dot(a, a, q)) * size) * tol;
        if (slack - scale > 0) *ok = 0;
        if (slack > -scale) binding++;
    }
    return binding;
}

/* One QP with m >= 2 rows and sets of at most k = min(q, 2) rows (_forward_small). */
static void solve_small(const double *Hinv, const double *F, const double *A, const double *b,
                        int64_t m, int64_t q, int zero_rows, const tolerances *tol, double *G,
                        double *s, double *r, double *u, uint8_t *found, int64_t *idx,
                        double *lam, double *aux) {
    double u0[2], gF[2];
    apply(Hinv, F, gF, q);
    for (int64_t i = 0; i < q; i++) u0[i] = -gF[i];
    double s_pad = zero_rows ? 0.0 : 1.0 / sqrt(tol->tiny);
    double r_max = 0.0;
    for (int64_t j = 0; j < m; j++) {
        const double *a = A + j * q;
        apply(Hinv, a, G + j * q, q);
        double d = dot(G + j * q, a, q);
        double e = dot(G + j * q, F, q);
        double sj = 1.0 / sqrt(d > tol->tiny ? d : tol->tiny);
        int nonzero = d > tol->tiny;
        if (zero_rows && !nonzero) sj = 0.0;
        s[j] = sj;
        r[j] = -((e + b[j]) * sj);
        if (fabs(r[j]) > r_max) r_max = fabs(r[j]);
    }
    double neg_tol = -(r_max * tol->kkt_tol);
    if (zero_rows) {
        for (int64_t j = 0; j < m; j++)
            if (s[j] == 0.0) r[j] -= BIG; /* never in the chosen set */
    }
    /* candidates in candidate_table order: empty set (score 0), singles, pairs j < l */
    int64_t p0 = m, p1 = m;
    double best = 0.0, c_best = 0.0, det_best = 1.0;
    for (int64_t j = 0; j < m; j++) {
        double score = r[j] * r[j];
        int bad = (r[j] < 0.0 ? r[j] : 0.0) < neg_tol;
        if (!bad && score > best) {
            best = score, p0 = j, p1 = m, c_best = 0.0, det_best = 1.0;
        }
    }
    if (q >= 2) {
        for (int64_t j = 0; j < m; j++) {
            for (int64_t l = j + 1; l < m; l++) {
                double c = dot(G + j * q, A + l * q, q) * s[j] * s[l];
                double det = 1.0 - c * c;
                double n_j = r[j] - c * r[l], n_l = r[l] - c * r[j];
                if ((n_j < n_l ? n_j : n_l) < neg_tol || det < tol->hadamard_tol) continue;
                double score = (n_j * r[j] + n_l * r[l]) / det;
                if (score > best) best = score, p0 = j, p1 = l, c_best = c, det_best = det;
            }
        }
    }
    /* multipliers of the chosen rows, the solve and one step of iterative refinement */
    int64_t rows[2] = {p0, p1};
    double ss[2], g_rows[2][2] = {{0.0, 0.0}, {0.0, 0.0}}, lm[2];
    double r0 = p0 < m ? r[p0] : 0.0, r1 = p1 < m ? r[p1] : 0.0;
    lm[0] = (r0 - c_best * r1) / det_best;
    lm[1] = (r1 - c_best * r0) / det_best;
    for (int t = 0; t < 2; t++) {
        ss[t] = rows[t] < m ? s[rows[t]] : s_pad;
        lm[t] *= ss[t];
        if (rows[t] < m) memcpy(g_rows[t], G + rows[t] * q, q * sizeof(double));
    }
    for (int64_t i = 0; i < q; i++) u[i] = u0[i] - (g_rows[0][i] * lm[0] + g_rows[1][i] * lm[1]);
    double res[2], step[2];
    for (int t = 0; t < 2; t++)
        res[t] = rows[t] < m ? (dot(A + rows[t] * q, u, q) - b[rows[t]]) * ss[t] : 0.0;
    for (int t = 0; t < 2; t++) step[t] = (res[t] - c_best * res[1 - t]) / det_best * ss[t];
    for (int64_t i = 0; i < q; i++) u[i] -= g_rows[0][i] * step[0] + g_rows[1][i] * step[1];
    int ok;
    int64_t binding = binding_rows(A, b, u, u0, m, q, tol->primal_tol, &ok);
    *found = ok && binding <= (p0 < m) + (p1 < m);
    for (int t = 0; t < 2; t++) {
        idx[t] = rows[t];
        lam[t] = rows[t] < m ? lm[t] + step[t] : 0.0;
        aux[2 + t] = rows[t] < m ? ss[t] : 0.0;
    }
    aux[0] = c_best, aux[1] = det_best;
}

/* One QP with a single row: u0 projected onto the half-space (ExplicitQP's m = 1 branch). */
static void solve_one_row(const double *Hinv, const double *F, const double *A, const double *b,
                          int64_t q, const tolerances *tol, double *u, uint8_t *found,
                          int64_t *idx, double *lam, double *aux) {
    double u0[2], ga[2];
    apply(Hinv, F, u0, q);
    for (int64_t i = 0; i < q; i++) u0[i] = -u0[i];
    apply(Hinv, A, ga, q);
    double d = dot(A, ga, q);
    double r = dot(A, u0, q) - b[0];
    int active = r > 0 && d > tol->tiny;
    double l = active ? r / d : 0.0;
    for (int64_t i = 0; i < q; i++) u[i] = u0[i] - (active ? ga[i] * l : 0.0);
    int ok;
    binding_rows(A, b, u, u0, 1, q, tol->primal_tol, &ok);
    *found = ok;
    idx[0] = active ? 0 : 1, idx[1] = 1;
    lam[0] = l, lam[1] = 0.0;
    aux[0] = 0.0, aux[1] = 1.0, aux[2] = active ? 1.0 / sqrt(d) : 0.0, aux[3] = 0.0;
}

/* Forward pass over a batch of n QPs. Hinv (n, q, q) or NULL for H = I, F (n, q), A (n, m, q),
 * b (n, m); writes u (n, q), found (n,), idx (n, 2), lam (n, 2), aux (n, 4). Returns 0, or -1
 * when out of memory. */
int abnet_qp_forward(int64_t n, int64_t m, int64_t q, const double *Hinv, const double *F,
                     const double *A, const double *b, int zero_rows, double kkt_tol,
                     double primal_tol, double hadamard_tol, double tiny, double *u,
                     uint8_t *found, int64_t *idx, double *lam, double *aux) {
    tolerances tol = {kkt_tol, primal_tol, hadamard_tol, tiny};
    double *work = malloc((size_t)(m * q + 2 * m + 1) * sizeof(double));
    if (work == NULL) return -1;
    double *G = work, *s = work + m * q, *r = work + m * q + m;
    for (int64_t i = 0; i < n; i++) {
        const double *H_i = Hinv == NULL ? NULL : Hinv + i * q * q;
        if (m == 1)
            solve_one_row(H_i, F + i * q, A + i * q, b + i, q, &tol, u + i * q, found + i,
                          idx + 2 * i, lam + 2 * i, aux + 4 * i);
        else
            solve_small(H_i, F + i * q, A + i * m * q, b + i * m, m, q, zero_rows, &tol, G, s, r,
                        u + i * q, found + i, idx + 2 * i, lam + 2 * i, aux + 4 * i);
    }
    free(work);
    return 0;
}

/* Backward pass: the KKT system of the selected set (ExplicitQP.backward). g (n, q) is dL/du;
 * writes dL/dH (n, q, q) unless gH is NULL, dL/dF (n, q), dL/dA (n, m, q), dL/db (n, m). */
void abnet_qp_backward(int64_t n, int64_t m, int64_t q, const double *Hinv, const double *A,
                       const double *u, const int64_t *idx, const double *lam,
                       const double *aux, const double *g, double *gH, double *gF, double *gA,
                       double *gb) {
    memset(gA, 0, (size_t)(n * m * q) * sizeof(double));
    memset(gb, 0, (size_t)(n * m) * sizeof(double));
    for (int64_t i = 0; i < n; i++) {
        const double *H_i = Hinv == NULL ? NULL : Hinv + i * q * q;
        const double *g_i = g + i * q, *u_i = u + i * q, *aux_i = aux + 4 * i;
        const int64_t *rows = idx + 2 * i;
        double c = aux_i[0], det = aux_i[1];
        double G[2][2] = {{0.0, 0.0}, {0.0, 0.0}}, x[2] = {0.0, 0.0}, w[2], a[2];
        for (int t = 0; t < 2; t++) {
            if (rows[t] >= m) continue;
            apply(H_i, A + (i * m + rows[t]) * q, G[t], q);
            x[t] = dot(G[t], g_i, q) * aux_i[2 + t];
        }
        for (int t = 0; t < 2; t++) w[t] = (x[t] - c * x[1 - t]) / det * aux_i[2 + t];
        apply(H_i, g_i, a, q);
        for (int64_t k = 0; k < q; k++) a[k] -= G[0][k] * w[0] + G[1][k] * w[1];
        for (int64_t k = 0; k < q; k++) gF[i * q + k] = -a[k];
        if (gH != NULL) {
            for (int64_t j = 0; j < q; j++)
                for (int64_t k = 0; k < q; k++)
                    gH[(i * q + j) * q + k] = -0.5 * (a[j] * u_i[k] + u_i[j] * a[k]);
        }
        for (int t = 0; t < 2; t++) {
            if (rows[t] >= m) continue;
            double *gA_row = gA + (i * m + rows[t]) * q;
            for (int64_t k = 0; k < q; k++) gA_row[k] -= lam[2 * i + t] * a[k] + w[t] * u_i[k];
            gb[i * m + rows[t]] += w[t];
        }
    }
}

/* max |x_i| over n entries; NaN when some entry is NaN (as torch's amax). */
static double max_abs(const double *x, int64_t n) {
    double mx = 0.0;
    int nan = 0;
    for (int64_t i = 0; i < n; i++) {
        double v = fabs(x[i]);
        nan |= v != v;
        mx = v > mx ? v : mx;
    }
    return nan ? NAN : mx;
}

/* Hsym = (H + H^T) / 2 and its inverse for one q x q matrix H (q <= 2); *gap = |h_01 - h_10|.
 * Returns min(h_00, det Hsym) (> 0 iff Hsym is positive definite; h_00 for q = 1). */
static double sym_inverse(const double *h, int64_t q, double *sym, double *inv, double *gap) {
    if (q == 1) {
        sym[0] = h[0], inv[0] = 1.0 / h[0], *gap = 0.0;
        return h[0];
    }
    double off = (h[1] + h[2]) * 0.5, d = h[0] * h[3] - off * off;
    *gap = fabs(h[1] - h[2]);
    sym[0] = h[0], sym[1] = off, sym[2] = off, sym[3] = h[3];
    inv[0] = h[3] / d, inv[1] = -off / d, inv[2] = -off / d, inv[3] = h[0] / d;
    return h[0] < d ? h[0] : d;
}

/* The value checks of check_inputs for q <= 2 in one pass, and the symmetrised H and its
 * inverse. H (n, q, q) or NULL, F (n, q), A (n, m, q) with m >= 1, b (n, m). Unless H is NULL,
 * writes Hsym = (H + H^T) / 2 and Hinv (n, q, q). out = [max|H| (if H), max|F|, max|A|, max|b|,
 * min_j max|a_j|, and if H: max|H - H^T|, min(h00, det Hsym) (> 0 iff every H is positive
 * definite)]; the first four are NaN when their tensor holds a NaN (the others are then
 * meaningless: the caller rejects the input first). */
void abnet_qp_check(int64_t n, int64_t m, int64_t q, const double *H, const double *F,
                    const double *A, const double *b, double *Hsym, double *Hinv, double *out) {
    double row_min = INFINITY, asym = 0.0, spd = INFINITY;
    for (int64_t j = 0; j < n * m; j++) {
        double row = fabs(A[j * q]);
        if (q == 2) row = fabs(A[j * q + 1]) > row ? fabs(A[j * q + 1]) : row;
        row_min = row < row_min ? row : row_min;
    }
    if (H != NULL) {
        for (int64_t i = 0; i < n; i++) {
            const double *h = H + i * q * q;
            double *sym = Hsym + i * q * q, *inv = Hinv + i * q * q;
            double gap, d = sym_inverse(h, q, sym, inv, &gap);
            asym = gap > asym ? gap : asym;
            spd = d < spd ? d : spd;
        }
    }
    int64_t k = 0;
    if (H != NULL) out[k++] = max_abs(H, n * q * q);
    out[k++] = max_abs(F, n * q), out[k++] = max_abs(A, n * m * q), out[k++] = max_abs(b, n * m);
    out[k++] = row_min;
    if (H != NULL) out[k++] = asym, out[k++] = spd;
}

/* solve_qp's QPInfo at u (n, q): max_j max(0, a_j u - b_j) * b_scale_j (b_scale NULL: 1) into
 * max_violation (n,), and whether each row binds, (a_j u - b_j) / (|b_j| + |a_j| (|u| + |u0|)
 * + tiny) >= -active_tol with u0 = H^-1 F, into active (n, m). As _violation and
 * _scaled_slack of _solve.py. */
void abnet_qp_info(int64_t n, int64_t m, int64_t q, const double *Hinv, const double *F,
                   const double *A, const double *b, const double *b_scale, const double *u,
                   double active_tol, double tiny, double *max_violation, uint8_t *active) {
    for (int64_t i = 0; i < n; i++) {
        const double *u_i = u + i * q, *A_i = A + i * m * q, *b_i = b + i * m;
        double u0[2];
        apply(Hinv == NULL ? NULL : Hinv + i * q * q, F + i * q, u0, q);
        double size = sqrt(dot(u_i, u_i, q)) + sqrt(dot(u0, u0, q));
        double worst = 0.0;
        for (int64_t j = 0; j < m; j++) {
            const double *a = A_i + j * q;
            double slack = dot(a, u_i, q) - b_i[j];
            double violation = slack > 0.0 ? slack : 0.0;
            if (b_scale != NULL) violation *= b_scale[i * m + j];
            worst = violation > worst ? violation : worst;
            double scale = fabs(b_i[j]) + sqrt(dot(a, a, q)) * size;
            active[i * m + j] = slack / (scale + tiny) >= -active_tol;
        }
        max_violation[i] = worst;
    }
}

/* ---- The fused entry of solve_qp's small-batch path (_fast.py): checks, inverse, solve. ----
 *
 * Inputs are read in place, float64 or float32 (f32 != 0), with a batch stride per tensor (in
 * elements, 0 for a tensor broadcast over the batch) and contiguous trailing dimensions; every
 * value is computed in float64 as on the path through check_inputs and abnet_qp_forward, with
 * the same formulas. */

#define FAST_MAX_M 64

static inline double load(const void *p, int f32, int64_t k) {
    return f32 ? (double)((const float *)p)[k] : ((const double *)p)[k];
}

static inline double fmax_nan(double mx, double v, int *bad) {
    double a = fabs(v);
    *bad |= !(a <= 1.79769313486231570815e308); /* NaN or infinite */
    return a > mx ? a : mx;
}

/* Checks and solves n QPs. lim = {kkt_tol, primal_tol, hadamard_tol, tiny, symmetry_tol,
 * explicit_max_cond, scale_above, scale_below}. Writes u (n, q) in the input dtype and per
 * sample `saved` = [H^-1 (q * q, with H) | u (q) | rows (2) | lam (2) | aux (4)] in float64
 * (for the backward pass; NULL: not kept).
 * Returns 0 when every check of check_inputs passes without rescaling, every H is well
 * conditioned for the explicit method and every QP is solved and verified; otherwise 1 (the
 * caller then takes the general path, which raises, rescales or falls back as it does). */
int abnet_qp_fast(int64_t n, int64_t m, int64_t q, int f32, const void *H, int64_t sH,
                  const void *F, int64_t sF, const void *A, int64_t sA, const void *b,
                  int64_t sb, const double *lim, void *u, double *saved) {
    if (m < 1 || m > FAST_MAX_M || q < 1 || q > 2) return 1;
    tolerances tol = {lim[0], lim[1], lim[2], lim[3]};
    double A_i[2 * FAST_MAX_M], b_i[FAST_MAX_M], G[2 * FAST_MAX_M], s[FAST_MAX_M];
    double r[FAST_MAX_M + 1], F_i[2], h[4], sym[4];
    double mH = 0.0, mF = 0.0, mA = 0.0, mb = 0.0, row_min = INFINITY, asym = 0.0;
    double spd = INFINITY;
    int bad = 0, ill = 0, missed = 0;
    int64_t width = (H != NULL ? q * q : 0) + q + 8;
    double scratch[12]; /* the saved values of one sample, when the caller keeps none */
    for (int64_t i = 0; i < n; i++) {
        double *keep = saved != NULL ? saved + i * width : scratch;
        double *inv = H != NULL ? keep : NULL;
        double *u_i = keep + (H != NULL ? q * q : 0);
        int64_t *rows = (int64_t *)(u_i + q);
        double *lam = u_i + q + 2, *aux = u_i + q + 4;
        for (int64_t k = 0; k < q; k++) F_i[k] = load(F, f32, i * sF + k), mF = fmax_nan(mF, F_i[k], &bad);
        for (int64_t j = 0; j < m; j++) {
            double row = 0.0;
            for (int64_t k = 0; k < q; k++) {
                double a = load(A, f32, i * sA + j * q + k);
                A_i[j * q + k] = a;
                row = fmax_nan(row, a, &bad);
            }
            mA = row > mA ? row : mA;
            row_min = row < row_min ? row : row_min;
            b_i[j] = load(b, f32, i * sb + j);
            mb = fmax_nan(mb, b_i[j], &bad);
        }
        if (H != NULL) {
            double big = 0.0, gap;
            for (int64_t k = 0; k < q * q; k++) h[k] = load(H, f32, i * sH + k), big = fmax_nan(big, h[k], &bad);
            mH = big > mH ? big : mH;
            double d = sym_inverse(h, q, sym, inv, &gap);
            asym = gap > asym ? gap : asym;
            spd = d < spd ? d : spd;
            /* the explicit method's per-sample conditioning test (_ill_conditioned) */
            double big_sym = 0.0, big_inv = 0.0;
            for (int64_t k = 0; k < q * q; k++) {
                big_sym = fabs(sym[k]) > big_sym ? fabs(sym[k]) : big_sym;
                big_inv = fabs(inv[k]) > big_inv ? fabs(inv[k]) : big_inv;
            }
            ill |= !(big_sym * big_inv <= lim[5]);
        }
        uint8_t found;
        if (m == 1)
            solve_one_row(inv, F_i, A_i, b_i, q, &tol, u_i, &found, rows, lam, aux);
        else
            solve_small(inv, F_i, A_i, b_i, m, q, 0, &tol, G, s, r, u_i, &found, rows, lam,
                        aux);
        missed |= !found;
        for (int64_t k = 0; k < q; k++) {
            if (f32)
                ((float *)u)[i * q + k] = (float)u_i[k];
            else
                ((double *)u)[i * q + k] = u_i[k];
        }
    }
    if (n == 0) return 1;
    double data = mF > mb ? mF : mb, biggest = mH > data ? mH : data;
    biggest = mA > biggest ? mA : biggest;
    int rescale = biggest > lim[6] || (0 < data && data < lim[7])
                  || (H != NULL && 0 < mH && mH < lim[7]) || (!f32 && row_min < lim[7]);
    int h_bad = H != NULL && (!(asym <= lim[4] * mH) || !(spd > 0));
    return bad || row_min == 0.0 || rescale || h_bad || ill || missed;
}

/* The backward pass of abnet_qp_fast for dL/du g (n, q) with strides (gs0, gs1), as
 * abnet_qp_backward. Each requested gradient (NULL: not wanted) is a float64 array shaped like
 * its input with batch stride t_s (0: broadcast, summed over the batch) and `t_len` entries
 * (zeroed first). */
void abnet_qp_fast_backward(int64_t n, int64_t m, int64_t q, int f32, int has_H, const void *A,
                            int64_t sA, const double *saved, const void *g, int64_t gs0,
                            int64_t gs1, double *gH, int64_t gH_s, int64_t gH_len, double *gF,
                            int64_t gF_s, int64_t gF_len, double *gA, int64_t gA_s,
                            int64_t gA_len, double *gb, int64_t gb_s, int64_t gb_len) {
    if (gH != NULL) memset(gH, 0, (size_t)gH_len * sizeof(double));
    if (gF != NULL) memset(gF, 0, (size_t)gF_len * sizeof(double));
    if (gA != NULL) memset(gA, 0, (size_t)gA_len * sizeof(double));
    if (gb != NULL) memset(gb, 0, (size_t)gb_len * sizeof(double));
    int64_t width = (has_H ? q * q : 0) + q + 8;
    for (int64_t i = 0; i < n; i++) {
        const double *keep = saved + i * width, *H_i = has_H ? keep : NULL;
        const double *u_i = keep + (has_H ? q * q : 0);
        const int64_t *rows = (const int64_t *)(u_i + q);
        const double *lam = u_i + q + 2, *aux_i = u_i + q + 4;
        double g_i[2], c = aux_i[0], det = aux_i[1];
        for (int64_t k = 0; k < q; k++) g_i[k] = load(g, f32, i * gs0 + k * gs1);
        double G[2][2] = {{0.0, 0.0}, {0.0, 0.0}}, x[2] = {0.0, 0.0}, w[2], a[2], a_row[2];
        for (int t = 0; t < 2; t++) {
            if (rows[t] >= m) continue;
            for (int64_t k = 0; k < q; k++) a_row[k] = load(A, f32, i * sA + rows[t] * q + k);
            apply(H_i, a_row, G[t], q);
            x[t] = dot(G[t], g_i, q) * aux_i[2 + t];
        }
        for (int t = 0; t < 2; t++) w[t] = (x[t] - c * x[1 - t]) / det * aux_i[2 + t];
        apply(H_i, g_i, a, q);
        for (int64_t k = 0; k < q; k++) a[k] -= G[0][k] * w[0] + G[1][k] * w[1];
        if (gF != NULL)
            for (int64_t k = 0; k < q; k++) gF[i * gF_s + k] -= a[k];
        if (gH != NULL) {
            for (int64_t j = 0; j < q; j++)
                for (int64_t k = 0; k < q; k++)
                    gH[i * gH_s + j * q + k] += -0.5 * (a[j] * u_i[k] + u_i[j] * a[k]);
        }
        for (int t = 0; t < 2; t++) {
            if (rows[t] >= m) continue;
            if (gA != NULL) {
                double *gA_row = gA + i * gA_s + rows[t] * q;
                for (int64_t k = 0; k < q; k++) gA_row[k] -= lam[t] * a[k] + w[t] * u_i[k];
            }
            if (gb != NULL) gb[i * gb_s + rows[t]] += w[t];
        }
    }
}
