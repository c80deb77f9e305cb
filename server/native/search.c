/*
 * query_pairs(trees_a, trees_b, T_world_a, T_world_b, cutoff, hints, out)
 *     Exact closest pair of m cloud pairs by dual-tree branch and bound over
 *     Trees (tree.c). See query_pairs_doc below for the contract.
 *
 * Exactness. A node-pair lower bound is the maximum of valid bounds on the
 * distance between any point of node a and any point of node b, with
 * T_a_b = inv(T_world_a) T_world_b (rotation transposed, not inverted):
 *   sphere (a's frame): dist(c_b', box_a) - r_b
 *   box    (a's frame): per-axis gap between box_a and the axis-aligned box
 *           enclosing the rotated box_b (half extents |R_a_b| h_b)
 *   box    (b's frame): the same with the roles swapped (skipped when the
 *           others already prune); it is what makes a flat floor patch vs a
 *           tilted link tight
 *   parent: the bound of the parent pair (a child pair is a subset).
 * Traversal is depth-first with an explicit stack, nearer child pairs first:
 * two nodes of about the same size (radii within BRUTE_RATIO) are split
 * together (the four child bounds in one AVX2 pass, bound4), otherwise the
 * node with the larger sphere; two small nodes of about the same size
 * (<= BRUTE_MAX points each) are compared point by point (leaf_leaf). A
 * node's posed box and a leaf's posed points are computed once per search
 * (Scratch). Bounds are reduced by a tiny
 * slack (1e-12 relative to the coordinates' and translations' magnitudes)
 * that covers floating-point rounding, so pruning never discards the true
 * closest pair. The cutoff is inflated by a relative 1e-12 internally
 * (plus the slack), so a pair whose distance equals the cutoff is reported
 * even when rounding puts it a hair above; such a reported distance may exceed
 * the cutoff by that margin (~1e-12 relative). When clear, the lower bound is
 * > the inflated cutoff.
 */
#include "search.h"
#include "pool.h"
#include "solid.h"

#include <pthread.h>
#include <stdlib.h>

/* Each pop removes one item and pushes at most 4, one level deeper in at least one
 * tree, so the stack holds at most 3 (depth_a + depth_b) + 1 <= 3 * 146 + 1 items
 * (n <= 2^30; a split leaves >= a quarter of the points on each side: depth <= 73). */
#define STACK_MAX 512
#define REL_EPS 1e-12
#ifndef BRUTE_MAX
#define BRUTE_MAX 64
#endif
#ifndef BRUTE_RATIO
#define BRUTE_RATIO 2.0
#endif

typedef struct {
    double R[9]; /* R_a_b, row-major */
    double A[9]; /* |R_a_b| */
    double t[3]; /* t_a_b */
    double tb[3]; /* t_b_a = -R_a_b^T t_a_b */
    double slack;
} Rel;

#ifdef CLEARANCE_STATS
static long long st_bounds, st_leafpairs, st_pointpairs, st_pops;
#define STAT(x) (x)++
#define STAT_ADD(x, v) (x) += (v)
#else
#define STAT(x) ((void)0)
#define STAT_ADD(x, v) ((void)0)
#endif

/* Per-thread scratch of one pair search: node boxes posed into the other cloud's frame and
 * b's points posed into a's frame, each computed on first use (stamped with the search's
 * generation). A node meets many nodes of the other tree; posing it once per search instead
 * of once per node pair halves the cost of a bound. */
typedef struct {
    double *pa;         /* a's nodes in b's frame: (node_count_a, 6) [R^T c_a + t_b, |R^T| h_a] */
    double *pb;         /* b's nodes in a's frame: (node_count_b, 6) [R c_b + t, |R| h_b] */
    double *qb;         /* b's points in a's frame, SoA (3, n_b) */
    uint32_t *sa, *sb;  /* node stamps of pa, pb */
    uint32_t *sq;       /* node stamps of qb (a node's points were posed) */
    size_t cap_na, cap_nb, cap_pb;
    uint32_t gen;
} Scratch;

/* One Scratch per thread, freed when the thread ends (a thread-specific key with a
 * destructor: a plain thread-local would leak the arrays of every thread that ends). */
static pthread_key_t scratch_key;
static pthread_once_t scratch_once = PTHREAD_ONCE_INIT;

static void scratch_free(void *p) {
    Scratch *W = p;
    free(W->pa);
    free(W->pb);
    free(W->qb);
    free(W->sa);
    free(W->sb);
    free(W->sq);
    free(W);
}

static void scratch_key_make(void) { pthread_key_create(&scratch_key, scratch_free); }

/* The calling thread's scratch, NULL when out of memory. */
static Scratch *thread_scratch(void) {
    pthread_once(&scratch_once, scratch_key_make);
    Scratch *W = pthread_getspecific(scratch_key);
    if (!W) {
        W = calloc(1, sizeof(Scratch));
        if (W && pthread_setspecific(scratch_key, W) != 0) {
            free(W);
            W = NULL;
        }
    }
    return W;
}

/* Room for this pair's trees; 0 on failure (out of memory: the caller poses without a cache). */
static int scratch_ready(Scratch *W, const TreeObject *TA, const TreeObject *TB) {
    size_t na = (size_t)TA->node_count, nb = (size_t)TB->node_count, npb = (size_t)TB->n;
    if (na > W->cap_na) {
        free(W->pa);
        free(W->sa);
        W->pa = malloc(sizeof(double) * 6 * na);
        W->sa = calloc(na, sizeof(uint32_t));
        W->cap_na = (W->pa && W->sa) ? na : 0;
        if (!W->cap_na) return 0;
        W->gen = 0;
        if (W->sb) memset(W->sb, 0, sizeof(uint32_t) * W->cap_nb);
        if (W->sq) memset(W->sq, 0, sizeof(uint32_t) * W->cap_nb);
    }
    if (nb > W->cap_nb || npb > W->cap_pb) {
        free(W->pb);
        free(W->sb);
        free(W->sq);
        free(W->qb);
        size_t cn = nb > W->cap_nb ? nb : W->cap_nb, cp = npb > W->cap_pb ? npb : W->cap_pb;
        W->pb = malloc(sizeof(double) * 6 * cn);
        W->sb = calloc(cn, sizeof(uint32_t));
        W->sq = calloc(cn, sizeof(uint32_t));
        W->qb = malloc(sizeof(double) * 3 * cp);
        W->cap_nb = (W->pb && W->sb && W->sq && W->qb) ? cn : 0;
        W->cap_pb = W->cap_nb ? cp : 0;
        if (!W->cap_nb) return 0;
        W->gen = 0;
        memset(W->sa, 0, sizeof(uint32_t) * W->cap_na);
    }
    if (++W->gen == 0) { /* wrapped: clear every stamp */
        memset(W->sa, 0, sizeof(uint32_t) * W->cap_na);
        memset(W->sb, 0, sizeof(uint32_t) * W->cap_nb);
        memset(W->sq, 0, sizeof(uint32_t) * W->cap_nb);
        W->gen = 1;
    }
    return 1;
}

/* b's node ib posed into a's frame: [R c_b + t (3), |R| h_b (3)] */
static inline const double *posed_b(const Node *nb, int32_t ib, const Rel *T, Scratch *W) {
    double *q = W->pb + 6 * (size_t)ib;
    if (W->sb[ib] != W->gen) {
        const double *R = T->R, *A = T->A;
        const double bx = nb->c[0], by = nb->c[1], bz = nb->c[2];
        const double hx = nb->h[0], hy = nb->h[1], hz = nb->h[2];
        q[0] = R[0] * bx + R[1] * by + R[2] * bz + T->t[0];
        q[1] = R[3] * bx + R[4] * by + R[5] * bz + T->t[1];
        q[2] = R[6] * bx + R[7] * by + R[8] * bz + T->t[2];
        q[3] = A[0] * hx + A[1] * hy + A[2] * hz;
        q[4] = A[3] * hx + A[4] * hy + A[5] * hz;
        q[5] = A[6] * hx + A[7] * hy + A[8] * hz;
        W->sb[ib] = W->gen;
    }
    return q;
}

/* a's node ia posed into b's frame: [R^T c_a + t_b (3), |R^T| h_a (3)] */
static inline const double *posed_a(const Node *na, int32_t ia, const Rel *T, Scratch *W) {
    double *q = W->pa + 6 * (size_t)ia;
    if (W->sa[ia] != W->gen) {
        const double *R = T->R, *A = T->A;
        const double ax = na->c[0], ay = na->c[1], az = na->c[2];
        const double hx = na->h[0], hy = na->h[1], hz = na->h[2];
        q[0] = R[0] * ax + R[3] * ay + R[6] * az + T->tb[0];
        q[1] = R[1] * ax + R[4] * ay + R[7] * az + T->tb[1];
        q[2] = R[2] * ax + R[5] * ay + R[8] * az + T->tb[2];
        q[3] = A[0] * hx + A[3] * hy + A[6] * hz;
        q[4] = A[1] * hx + A[4] * hy + A[7] * hz;
        q[5] = A[2] * hx + A[5] * hy + A[8] * hz;
        W->sa[ia] = W->gen;
    }
    return q;
}

/* Squared lower bound on the distance between any point of node ia and any of node ib,
 * at least `floor2` (the parent pair's bound: a child pair is a subset); the
 * second (b-frame) bound is skipped when the first already reaches `prune2`. */
static inline __attribute__((always_inline)) double node_lb2(const Node *NA, const Node *NB, int32_t ia, int32_t ib,
                                                              const Rel *T, Scratch *W, double floor2, double prune2) {
    STAT(st_bounds);
    const Node *na = NA + ia, *nb = NB + ib;
    const double *q = posed_b(nb, ib, T, W);
    double d0 = fabs(q[0] - na->c[0]) - na->h[0];
    double d1 = fabs(q[1] - na->c[1]) - na->h[1];
    double d2 = fabs(q[2] - na->c[2]) - na->h[2];
    /* box of b (rotated, enclosed axis-aligned) vs box of a */
    double e0 = d0 - q[3] - T->slack;
    double e1 = d1 - q[4] - T->slack;
    double e2 = d2 - q[5] - T->slack;
    e0 = e0 > 0.0 ? e0 : 0.0;
    e1 = e1 > 0.0 ? e1 : 0.0;
    e2 = e2 > 0.0 ? e2 : 0.0;
    double lbb = e0 * e0 + e1 * e1 + e2 * e2;
    if (floor2 > lbb) lbb = floor2;
    /* each further bound only when the ones so far do not prune: the returned value is
     * then still a valid bound, just not the tightest (it is >= prune2 anyway) */
    if (lbb >= prune2) return lbb;
    /* box of b vs the enclosing box of rotated box a, in b's frame */
    const double *p = posed_a(na, ia, T, W);
    e0 = fabs(p[0] - nb->c[0]) - nb->h[0] - p[3] - T->slack;
    e1 = fabs(p[1] - nb->c[1]) - nb->h[1] - p[4] - T->slack;
    e2 = fabs(p[2] - nb->c[2]) - nb->h[2] - p[5] - T->slack;
    e0 = e0 > 0.0 ? e0 : 0.0;
    e1 = e1 > 0.0 ? e1 : 0.0;
    e2 = e2 > 0.0 ? e2 : 0.0;
    double lb2 = e0 * e0 + e1 * e1 + e2 * e2;
    if (lb2 > lbb) lbb = lb2;
    if (lbb >= prune2) return lbb;
    /* sphere of b vs box of a */
    d0 = d0 > 0.0 ? d0 : 0.0;
    d1 = d1 > 0.0 ? d1 : 0.0;
    d2 = d2 > 0.0 ? d2 : 0.0;
    double s2 = d0 * d0 + d1 * d1 + d2 * d2;
    double rr = nb->r + T->slack;
    if (s2 > rr * rr) {
        double s = sqrt(s2) - rr;
        s *= s;
        if (s > lbb) lbb = s;
    }
    return lbb;
}

typedef struct {
    int32_t a, b;
    double lb2;
} Item;

typedef struct {
    double best2;  /* squared distance of the best pair so far (or the cutoff) */
    double lbmin2; /* min bound / distance of everything pruned or evaluated and rejected */
    int32_t bi, bj;
    int found;
} Search;

/* The leaf kernels, in a portable and an AVX2 version each (picked at module init); both do
 * the same arithmetic in the same order (separate multiplies and adds, no fused ones), so
 * results do not depend on the CPU and a rescan finds a minimiser bit-exactly.
 *
 * pose:   q = R p + t for n points of b (SoA), into a's frame. P: R (9), t (3).
 * screen: g2 = squared distance from each q to a's box. B: centre (3), half extents + slack (3).
 * min_d2: min over a's points (SoA) of |p - q|^2. */
typedef void (*PoseFn)(const double *bx, const double *by, const double *bz, int n, const double *P, double *qx,
                       double *qy, double *qz);
typedef void (*ScreenFn)(const double *qx, const double *qy, const double *qz, int n, const double *B, double *g2);
typedef double (*MinD2Fn)(const double *ax, const double *ay, const double *az, int ca, double qx, double qy,
                          double qz);

static void pose_scalar(const double *bx, const double *by, const double *bz, int n, const double *P, double *qx,
                        double *qy, double *qz) {
    for (int j = 0; j < n; j++) {
        const double x = bx[j], y = by[j], z = bz[j];
        qx[j] = P[0] * x + P[1] * y + P[2] * z + P[9];
        qy[j] = P[3] * x + P[4] * y + P[5] * z + P[10];
        qz[j] = P[6] * x + P[7] * y + P[8] * z + P[11];
    }
}

static void screen_scalar(const double *qx, const double *qy, const double *qz, int n, const double *B, double *g2) {
    for (int j = 0; j < n; j++) {
        double gx = fabs(qx[j] - B[0]) - B[3], gy = fabs(qy[j] - B[1]) - B[4], gz = fabs(qz[j] - B[2]) - B[5];
        gx = gx > 0.0 ? gx : 0.0;
        gy = gy > 0.0 ? gy : 0.0;
        gz = gz > 0.0 ? gz : 0.0;
        g2[j] = gx * gx + gy * gy + gz * gz;
    }
}

static double min_d2_scalar(const double *ax, const double *ay, const double *az, int ca, double qx, double qy,
                            double qz) {
    double m = INFINITY;
    for (int i = 0; i < ca; i++) {
        double dx = ax[i] - qx, dy = ay[i] - qy, dz = az[i] - qz;
        double d2 = dx * dx + dy * dy + dz * dz;
        m = d2 < m ? d2 : m;
    }
    return m;
}

#if defined(__x86_64__) && defined(__GNUC__)
#include <immintrin.h>
#define AVX2 __attribute__((target("avx2")))
/* The AVX2 kernels take 4 points at a time; the last block of a count that is not a multiple
 * of 4 is the window of 4 ending at the count (win4), overlapping the one before: a minimum
 * seen twice, or a value written twice, does not change. Counts below 4 go to the portable
 * kernels. */
static inline int win4(int j, int n) { return j + 4 <= n ? j : n - 4; }

AVX2 static double min_d2_avx2(const double *ax, const double *ay, const double *az, int ca, double qx, double qy,
                               double qz) {
    if (ca < 4) return min_d2_scalar(ax, ay, az, ca, qx, qy, qz);
    const __m256d vx = _mm256_set1_pd(qx), vy = _mm256_set1_pd(qy), vz = _mm256_set1_pd(qz);
    __m256d m = _mm256_set1_pd(INFINITY);
    for (int j = 0; j < ca; j += 4) {
        const int i = win4(j, ca);
        __m256d dx = _mm256_sub_pd(_mm256_loadu_pd(ax + i), vx);
        __m256d dy = _mm256_sub_pd(_mm256_loadu_pd(ay + i), vy);
        __m256d dz = _mm256_sub_pd(_mm256_loadu_pd(az + i), vz);
        __m256d d2 = _mm256_add_pd(_mm256_add_pd(_mm256_mul_pd(dx, dx), _mm256_mul_pd(dy, dy)), _mm256_mul_pd(dz, dz));
        m = _mm256_min_pd(m, d2);
    }
    __m128d h = _mm_min_pd(_mm256_castpd256_pd128(m), _mm256_extractf128_pd(m, 1));
    h = _mm_min_sd(h, _mm_unpackhi_pd(h, h));
    return _mm_cvtsd_f64(h);
}

AVX2 static void pose_avx2(const double *bx, const double *by, const double *bz, int n, const double *P, double *qx,
                           double *qy, double *qz) {
    if (n < 4) {
        pose_scalar(bx, by, bz, n, P, qx, qy, qz);
        return;
    }
    __m256d r[12];
    for (int k = 0; k < 12; k++) r[k] = _mm256_set1_pd(P[k]);
    for (int w = 0; w < n; w += 4) {
        const int j = win4(w, n);
        const __m256d x = _mm256_loadu_pd(bx + j), y = _mm256_loadu_pd(by + j), z = _mm256_loadu_pd(bz + j);
        /* ((R0 x + R1 y) + R2 z) + t0: the portable version's order */
        _mm256_storeu_pd(qx + j, _mm256_add_pd(_mm256_add_pd(_mm256_add_pd(_mm256_mul_pd(r[0], x), _mm256_mul_pd(r[1], y)),
                                                             _mm256_mul_pd(r[2], z)), r[9]));
        _mm256_storeu_pd(qy + j, _mm256_add_pd(_mm256_add_pd(_mm256_add_pd(_mm256_mul_pd(r[3], x), _mm256_mul_pd(r[4], y)),
                                                             _mm256_mul_pd(r[5], z)), r[10]));
        _mm256_storeu_pd(qz + j, _mm256_add_pd(_mm256_add_pd(_mm256_add_pd(_mm256_mul_pd(r[6], x), _mm256_mul_pd(r[7], y)),
                                                             _mm256_mul_pd(r[8], z)), r[11]));
    }
}

AVX2 static void screen_avx2(const double *qx, const double *qy, const double *qz, int n, const double *B, double *g2) {
    if (n < 4) {
        screen_scalar(qx, qy, qz, n, B, g2);
        return;
    }
    const __m256d zero = _mm256_setzero_pd(), sign = _mm256_set1_pd(-0.0);
    const __m256d cx = _mm256_set1_pd(B[0]), cy = _mm256_set1_pd(B[1]), cz = _mm256_set1_pd(B[2]);
    const __m256d hx = _mm256_set1_pd(B[3]), hy = _mm256_set1_pd(B[4]), hz = _mm256_set1_pd(B[5]);
    for (int w = 0; w < n; w += 4) {
        const int j = win4(w, n);
        __m256d gx = _mm256_max_pd(_mm256_sub_pd(_mm256_andnot_pd(sign, _mm256_sub_pd(_mm256_loadu_pd(qx + j), cx)), hx), zero);
        __m256d gy = _mm256_max_pd(_mm256_sub_pd(_mm256_andnot_pd(sign, _mm256_sub_pd(_mm256_loadu_pd(qy + j), cy)), hy), zero);
        __m256d gz = _mm256_max_pd(_mm256_sub_pd(_mm256_andnot_pd(sign, _mm256_sub_pd(_mm256_loadu_pd(qz + j), cz)), hz), zero);
        _mm256_storeu_pd(g2 + j, _mm256_add_pd(_mm256_add_pd(_mm256_mul_pd(gx, gx), _mm256_mul_pd(gy, gy)),
                                               _mm256_mul_pd(gz, gz)));
    }
}
#endif

static MinD2Fn min_d2 = min_d2_scalar;
static PoseFn pose_pts = pose_scalar;
static ScreenFn screen = screen_scalar;


/* b's points screened against a's box a chunk at a time */
#define CHUNK 64

/* Every point of node ia against every point of node ib (leaves, or small nodes of about the same size). */
static void leaf_leaf(const TreeObject *TA, const TreeObject *TB, int32_t ia, int32_t ib, const Rel *T, Scratch *W,
                      Search *S) {
    const Node *na = TA->nodes + ia, *nb = TB->nodes + ib;
    const Py_ssize_t nA = TA->n, nB = TB->n;
    const double *ax = TA->soa + na->start, *ay = ax + nA, *az = ay + nA;
    const int ca = na->count, cb = nb->count;
    /* b's points in a's frame: posed once per search and node */
    double *qx = W->qb + nb->start, *qy = qx + nB, *qz = qy + nB;
    if (W->sq[ib] != W->gen) {
        const double P[12] = {T->R[0], T->R[1], T->R[2], T->R[3], T->R[4], T->R[5],
                              T->R[6], T->R[7], T->R[8], T->t[0], T->t[1], T->t[2]};
        const double *bx = TB->soa + nb->start;
        pose_pts(bx, bx + nB, bx + 2 * nB, cb, P, qx, qy, qz);
        W->sq[ib] = W->gen;
    }
    const double B[6] = {na->c[0], na->c[1], na->c[2], na->h[0] + T->slack, na->h[1] + T->slack, na->h[2] + T->slack};
    double best2 = S->best2, lbmin2 = S->lbmin2;
    int32_t bi = -1, bj = -1;
    double g2[CHUNK];
    for (int j0 = 0; j0 < cb; j0 += CHUNK) {
        const int nj = cb - j0 < CHUNK ? cb - j0 : CHUNK;
        screen(qx + j0, qy + j0, qz + j0, nj, B, g2);
        for (int j = 0; j < nj; j++) {
            if (g2[j] >= best2) {
                if (g2[j] < lbmin2) lbmin2 = g2[j];
                continue;
            }
            STAT_ADD(st_pointpairs, ca);
            const double x = qx[j0 + j], y = qy[j0 + j], z = qz[j0 + j];
            const double m = min_d2(ax, ay, az, ca, x, y, z);
            if (m < best2) {
                for (int i = 0; i < ca; i++) { /* the minimiser: same arithmetic, first index */
                    double dx = ax[i] - x, dy = ay[i] - y, dz = az[i] - z;
                    if (dx * dx + dy * dy + dz * dz == m) {
                        bi = i;
                        break;
                    }
                }
                best2 = m;
                bj = j0 + j;
            } else if (m < lbmin2) {
                lbmin2 = m;
            }
        }
    }
    S->lbmin2 = lbmin2;
    if (bi >= 0) {
        S->best2 = best2;
        S->bi = na->start + bi;
        S->bj = nb->start + bj;
        S->found = 1;
    }
}

/* Every point pair, no index: the fallback when the scratch cannot be allocated (exact, slow). */
static void brute_pair(const TreeObject *TA, const TreeObject *TB, const Rel *T, Search *S) {
    const double *R = T->R;
    for (Py_ssize_t j = 0; j < TB->n; j++) {
        const double *q = TB->pts + 3 * j;
        double x = R[0] * q[0] + R[1] * q[1] + R[2] * q[2] + T->t[0];
        double y = R[3] * q[0] + R[4] * q[1] + R[5] * q[2] + T->t[1];
        double z = R[6] * q[0] + R[7] * q[1] + R[8] * q[2] + T->t[2];
        for (Py_ssize_t i = 0; i < TA->n; i++) {
            const double *p = TA->pts + 3 * i;
            double dx = p[0] - x, dy = p[1] - y, dz = p[2] - z;
            double d2 = dx * dx + dy * dy + dz * dz;
            if (d2 < S->best2) {
                S->best2 = d2;
                S->bi = (int32_t)i;
                S->bj = (int32_t)j;
                S->found = 1;
            } else if (d2 < S->lbmin2) {
                S->lbmin2 = d2;
            }
        }
    }
}

/* The bounds of the four child pairs (ca[i], cb[j]) -> l[2 i + j]: node_lb2 four times, or
 * (AVX2) the same three bounds in four lanes at once. */
typedef void (*Bound4Fn)(const Node *NA, const Node *NB, const int32_t *ca, const int32_t *cb, const Rel *T,
                         Scratch *W, double floor2, double prune2, double *l);

static void bound4_scalar(const Node *NA, const Node *NB, const int32_t *ca, const int32_t *cb, const Rel *T,
                          Scratch *W, double floor2, double prune2, double *l) {
    for (int q = 0; q < 4; q++) l[q] = node_lb2(NA, NB, ca[q >> 1], cb[q & 1], T, W, floor2, prune2);
}

#if defined(__x86_64__) && defined(__GNUC__)
AVX2 static void bound4_avx2(const Node *NA, const Node *NB, const int32_t *ca, const int32_t *cb, const Rel *T,
                             Scratch *W, double floor2, double prune2, double *l) {
    (void)prune2;
    STAT_ADD(st_bounds, 4);
    const Node *a0 = NA + ca[0], *a1 = NA + ca[1], *b0 = NB + cb[0], *b1 = NB + cb[1];
    const double *q0 = posed_b(b0, cb[0], T, W), *q1 = posed_b(b1, cb[1], T, W);
    const double *p0 = posed_a(a0, ca[0], T, W), *p1 = posed_a(a1, ca[1], T, W);
    /* lanes (low to high): (a0, b0), (a0, b1), (a1, b0), (a1, b1). Fields are moved into
     * lanes from 4-double loads (a Node starts c[3], h[3], r; a posed record has 6 doubles):
     * "A" layout [x0, x0, x1, x1] for a's side, "B" layout [y0, y1, y0, y1] for b's. */
    __m256d A_[6], B_[7], Q_[6], P_[6];
    {
        const __m256d u0 = _mm256_loadu_pd(a0->c), u1 = _mm256_loadu_pd(a1->c);      /* c0 c1 c2 h0 */
        const __m256d w0 = _mm256_loadu_pd(a0->h + 1), w1 = _mm256_loadu_pd(a1->h + 1); /* h1 h2 r . */
        __m256d lo = _mm256_permute2f128_pd(u0, u1, 0x20), hi = _mm256_permute2f128_pd(u0, u1, 0x31);
        A_[0] = _mm256_unpacklo_pd(lo, lo), A_[1] = _mm256_unpackhi_pd(lo, lo);
        A_[2] = _mm256_unpacklo_pd(hi, hi), A_[3] = _mm256_unpackhi_pd(hi, hi);
        lo = _mm256_permute2f128_pd(w0, w1, 0x20);
        A_[4] = _mm256_unpacklo_pd(lo, lo), A_[5] = _mm256_unpackhi_pd(lo, lo);
        const __m256d x0 = _mm256_loadu_pd(p0), x1 = _mm256_loadu_pd(p1);
        const __m256d y0 = _mm256_loadu_pd(p0 + 2), y1 = _mm256_loadu_pd(p1 + 2); /* p2 p3 p4 p5 */
        lo = _mm256_permute2f128_pd(x0, x1, 0x20), hi = _mm256_permute2f128_pd(x0, x1, 0x31);
        P_[0] = _mm256_unpacklo_pd(lo, lo), P_[1] = _mm256_unpackhi_pd(lo, lo);
        P_[2] = _mm256_unpacklo_pd(hi, hi), P_[3] = _mm256_unpackhi_pd(hi, hi);
        hi = _mm256_permute2f128_pd(y0, y1, 0x31); /* p4 p5 of each */
        P_[4] = _mm256_unpacklo_pd(hi, hi), P_[5] = _mm256_unpackhi_pd(hi, hi);
    }
    {
        const __m256d u0 = _mm256_loadu_pd(b0->c), u1 = _mm256_loadu_pd(b1->c);
        const __m256d w0 = _mm256_loadu_pd(b0->h + 1), w1 = _mm256_loadu_pd(b1->h + 1);
        __m256d l = _mm256_unpacklo_pd(u0, u1), h = _mm256_unpackhi_pd(u0, u1); /* [y0 y1 | y0' y1'] */
        B_[0] = _mm256_permute4x64_pd(l, 0x44), B_[2] = _mm256_permute4x64_pd(l, 0xEE);
        B_[1] = _mm256_permute4x64_pd(h, 0x44), B_[3] = _mm256_permute4x64_pd(h, 0xEE);
        l = _mm256_unpacklo_pd(w0, w1), h = _mm256_unpackhi_pd(w0, w1);
        B_[4] = _mm256_permute4x64_pd(l, 0x44), B_[6] = _mm256_permute4x64_pd(l, 0xEE); /* h1, r */
        B_[5] = _mm256_permute4x64_pd(h, 0x44);                                          /* h2 */
        const __m256d x0 = _mm256_loadu_pd(q0), x1 = _mm256_loadu_pd(q1);
        const __m256d y0 = _mm256_loadu_pd(q0 + 2), y1 = _mm256_loadu_pd(q1 + 2);
        l = _mm256_unpacklo_pd(x0, x1), h = _mm256_unpackhi_pd(x0, x1);
        Q_[0] = _mm256_permute4x64_pd(l, 0x44), Q_[2] = _mm256_permute4x64_pd(l, 0xEE);
        Q_[1] = _mm256_permute4x64_pd(h, 0x44), Q_[3] = _mm256_permute4x64_pd(h, 0xEE);
        l = _mm256_unpacklo_pd(y0, y1), h = _mm256_unpackhi_pd(y0, y1);
        Q_[4] = _mm256_permute4x64_pd(l, 0xEE), Q_[5] = _mm256_permute4x64_pd(h, 0xEE);
    }
    const __m256d zero = _mm256_setzero_pd(), sign = _mm256_set1_pd(-0.0), slack = _mm256_set1_pd(T->slack);
    __m256d lbb = _mm256_set1_pd(floor2), s2 = zero;
    __m256d d, e;
    /* a's frame: b's posed box against a's box; b's sphere against a's box */
    d = _mm256_sub_pd(_mm256_andnot_pd(sign, _mm256_sub_pd(Q_[0], A_[0])), A_[3]);
    e = _mm256_max_pd(_mm256_sub_pd(_mm256_sub_pd(d, Q_[3]), slack), zero);
    __m256d box = _mm256_mul_pd(e, e);
    d = _mm256_max_pd(d, zero);
    s2 = _mm256_mul_pd(d, d);
    d = _mm256_sub_pd(_mm256_andnot_pd(sign, _mm256_sub_pd(Q_[1], A_[1])), A_[4]);
    e = _mm256_max_pd(_mm256_sub_pd(_mm256_sub_pd(d, Q_[4]), slack), zero);
    box = _mm256_add_pd(box, _mm256_mul_pd(e, e));
    d = _mm256_max_pd(d, zero);
    s2 = _mm256_add_pd(s2, _mm256_mul_pd(d, d));
    d = _mm256_sub_pd(_mm256_andnot_pd(sign, _mm256_sub_pd(Q_[2], A_[2])), A_[5]);
    e = _mm256_max_pd(_mm256_sub_pd(_mm256_sub_pd(d, Q_[5]), slack), zero);
    box = _mm256_add_pd(box, _mm256_mul_pd(e, e));
    d = _mm256_max_pd(d, zero);
    s2 = _mm256_add_pd(s2, _mm256_mul_pd(d, d));
    lbb = _mm256_max_pd(lbb, box);
    /* b's frame: a's posed box against b's box */
    e = _mm256_max_pd(_mm256_sub_pd(_mm256_sub_pd(_mm256_sub_pd(_mm256_andnot_pd(sign, _mm256_sub_pd(P_[0], B_[0])),
                                                                B_[3]), P_[3]), slack), zero);
    box = _mm256_mul_pd(e, e);
    e = _mm256_max_pd(_mm256_sub_pd(_mm256_sub_pd(_mm256_sub_pd(_mm256_andnot_pd(sign, _mm256_sub_pd(P_[1], B_[1])),
                                                                B_[4]), P_[4]), slack), zero);
    box = _mm256_add_pd(box, _mm256_mul_pd(e, e));
    e = _mm256_max_pd(_mm256_sub_pd(_mm256_sub_pd(_mm256_sub_pd(_mm256_andnot_pd(sign, _mm256_sub_pd(P_[2], B_[2])),
                                                                B_[5]), P_[5]), slack), zero);
    box = _mm256_add_pd(box, _mm256_mul_pd(e, e));
    lbb = _mm256_max_pd(lbb, box);
    /* sphere: (|gap| - r)^2 where |gap| > r */
    e = _mm256_max_pd(_mm256_sub_pd(_mm256_sqrt_pd(s2), _mm256_add_pd(B_[6], slack)), zero);
    lbb = _mm256_max_pd(lbb, _mm256_mul_pd(e, e));
    _mm256_storeu_pd(l, lbb);
}
#endif

static Bound4Fn bound4 = bound4_scalar;

void search_init(void) {
#if defined(__x86_64__) && defined(__GNUC__)
    __builtin_cpu_init();
    if (__builtin_cpu_supports("avx2")) {
        min_d2 = min_d2_avx2;
        pose_pts = pose_avx2;
        screen = screen_avx2;
        bound4 = bound4_avx2;
    }
#endif
}

static void search_pair(const TreeObject *TA, const TreeObject *TB, const Rel *T, Search *S) {
    Scratch *W = thread_scratch();
    if (!W || !scratch_ready(W, TA, TB)) {
        brute_pair(TA, TB, T, S);
        return;
    }
    Item stack[STACK_MAX];
    int sp = 0;
    const Node *NA = TA->nodes, *NB = TB->nodes;
    double lb = node_lb2(NA, NB, 0, 0, T, W, 0.0, INFINITY);
    if (lb >= S->best2) {
        if (lb < S->lbmin2) S->lbmin2 = lb;
        return;
    }
    stack[sp].a = 0;
    stack[sp].b = 0;
    stack[sp].lb2 = lb;
    sp++;
    while (sp > 0) {
        Item it = stack[--sp];
        if (it.lb2 >= S->best2) {
            if (it.lb2 < S->lbmin2) S->lbmin2 = it.lb2;
            continue;
        }
        const Node *na = &NA[it.a], *nb = &NB[it.b];
        const int leafa = na->right < 0, leafb = nb->right < 0;
        STAT(st_pops);
        /* Brute force once both nodes are small and of about the same size: fewer bounds
         * than descending to the 4-point leaves, while a small link face over a dense
         * environment (node radii far apart) still descends to the tight leaf boxes. */
        if ((leafa && leafb) || (na->count <= BRUTE_MAX && nb->count <= BRUTE_MAX && na->r <= BRUTE_RATIO * nb->r &&
                                 nb->r <= BRUTE_RATIO * na->r)) {
            STAT(st_leafpairs);
            leaf_leaf(TA, TB, it.a, it.b, T, W, S);
            continue;
        }
        if (!leafa && !leafb && na->r <= BRUTE_RATIO * nb->r && nb->r <= BRUTE_RATIO * na->r) {
            /* both nodes about the same size: split both, the four child pairs bounded at once */
            const int32_t ca[2] = {it.a + 1, na->right}, cb[2] = {it.b + 1, nb->right};
            double l[4];
            const double best2 = S->best2;
            bound4(NA, NB, ca, cb, T, W, it.lb2, best2, l);
            Item kids[4];
            int nk = 0;
            for (int q = 0; q < 4; q++) {
                if (l[q] >= best2) {
                    if (l[q] < S->lbmin2) S->lbmin2 = l[q];
                    continue;
                }
                /* insertion by bound, farthest first: the nearest is pushed last, popped first */
                int w = nk++;
                while (w > 0 && kids[w - 1].lb2 < l[q]) {
                    kids[w] = kids[w - 1];
                    w--;
                }
                kids[w].a = ca[q >> 1];
                kids[w].b = cb[q & 1];
                kids[w].lb2 = l[q];
            }
            for (int q = 0; q < nk; q++) stack[sp++] = kids[q];
            continue;
        }
        int32_t a1, a2, b1, b2;
        if (!leafa && (leafb || na->r >= nb->r)) {
            a1 = it.a + 1;
            a2 = na->right;
            b1 = b2 = it.b;
        } else {
            a1 = a2 = it.a;
            b1 = it.b + 1;
            b2 = nb->right;
        }
        const double best2 = S->best2;
        double l1 = node_lb2(NA, NB, a1, b1, T, W, it.lb2, best2);
        double l2 = node_lb2(NA, NB, a2, b2, T, W, it.lb2, best2);
        /* push the farther first so the nearer is popped first */
        if (l1 > l2) {
            double tl = l1;
            l1 = l2;
            l2 = tl;
            int32_t t = a1;
            a1 = a2;
            a2 = t;
            t = b1;
            b1 = b2;
            b2 = t;
        }
        if (l2 >= best2) {
            if (l2 < S->lbmin2) S->lbmin2 = l2;
        } else {
            stack[sp].a = a2;
            stack[sp].b = b2;
            stack[sp].lb2 = l2;
            sp++;
        }
        if (l1 >= best2) {
            if (l1 < S->lbmin2) S->lbmin2 = l1;
        } else {
            stack[sp].a = a1;
            stack[sp].b = b1;
            stack[sp].lb2 = l1;
            sp++;
        }
    }
}

typedef struct {
    Py_buffer Ta, Tb, cut, hints, out;
    int have[5];
} Bufs;

static void release_bufs(Bufs *B) {
    Py_buffer *all[5] = {&B->Ta, &B->Tb, &B->cut, &B->hints, &B->out};
    for (int i = 0; i < 5; i++)
        if (B->have[i]) PyBuffer_Release(all[i]);
}

static const double NaN_ = NAN;

/* x_world = T x (row-major 4x4) */
static inline void to_world(const double *T, const double *x, double *w) {
    for (int k = 0; k < 3; k++) w[k] = T[4 * k] * x[0] + T[4 * k + 1] * x[1] + T[4 * k + 2] * x[2] + T[4 * k + 3];
}

/* Points of one cloud strictly inside the other's closed solid (solid.c): the pair is penetrating. The row
 * becomes [-depth, -depth, pa, pb, dir]: pa - pb = -depth dir, dir the way a moves out of the contact (from
 * a's point inside b's solid to b's surface, or from a's surface to b's point inside a's solid), the deeper
 * of the two sides. The point search's row stands when neither side has a point inside. */
static void penetration(const TreeObject *TA, const TreeObject *TB, const double *Ta, const double *Tb, const Rel *T,
                        double *out) {
    const double RT[9] = {T->R[0], T->R[3], T->R[6], T->R[1], T->R[4], T->R[7], T->R[2], T->R[5], T->R[8]};
    int32_t ia = -1, ib = -1;
    double sa[3], sb[3], da = 0.0, db = 0.0;
    if (TB->parts) da = solid_depth(TA, TB, RT, T->tb, &ia, sb); /* a's points in b's frame: R^T x + t_b_a */
    if (TA->parts) db = solid_depth(TB, TA, T->R, T->t, &ib, sa); /* b's points in a's frame: R x + t_a_b */
    if (!(da > 0.0 || db > 0.0)) return;
    double pa[3], pb[3];
    if (da >= db) {
        to_world(Ta, TA->pts + 3 * (size_t)ia, pa);
        to_world(Tb, sb, pb);
    } else {
        to_world(Ta, sa, pa);
        to_world(Tb, TB->pts + 3 * (size_t)ib, pb);
    }
    const double v[3] = {pb[0] - pa[0], pb[1] - pa[1], pb[2] - pa[2]};
    const double depth = sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    out[0] = out[1] = -depth;
    for (int k = 0; k < 3; k++) {
        out[2 + k] = pa[k];
        out[5 + k] = pb[k];
        out[8 + k] = depth > 0.0 ? v[k] / depth : 0.0;
    }
}

/* The broad phase: the two clouds' posed bounding spheres (each enclosing its points and its solid) farther apart
 * than the cutoff make the pair clear at once, with the spheres' gap as its lower bound: a far pair costs two
 * posed centres and a square root, before any relative pose, scratch or tree node is touched. 1 when clear. */
static int far_apart(const TreeObject *TA, const TreeObject *TB, const double *Ta, const double *Tb, double cutoff,
                     int64_t *hint, double *out) {
    if (isinf(cutoff)) return 0;
    const double *a = TA->nodes[0].c, *b = TB->nodes[0].c;
    double v2 = 0.0;
    for (int k = 0; k < 3; k++) {
        const double ca = Ta[4 * k] * a[0] + Ta[4 * k + 1] * a[1] + Ta[4 * k + 2] * a[2] + Ta[4 * k + 3];
        const double cb = Tb[4 * k] * b[0] + Tb[4 * k + 1] * b[1] + Tb[4 * k + 2] * b[2] + Tb[4 * k + 3];
        v2 += (ca - cb) * (ca - cb);
    }
    const double tw = fabs(Ta[3]) + fabs(Ta[7]) + fabs(Ta[11]) + fabs(Tb[3]) + fabs(Tb[7]) + fabs(Tb[11]);
    const double slack = REL_EPS * (1.0 + TA->scale + TB->scale + tw);
    const double reach = TA->bound_r + TB->bound_r + cutoff + REL_EPS * (1.0 + cutoff) + 2.0 * slack;
    if (v2 <= reach * reach) return 0;
    const double gap = sqrt(v2) - TA->bound_r - TB->bound_r - slack; /* > the inflated cutoff */
    out[0] = INFINITY;
    out[1] = gap > cutoff ? gap : nextafter(cutoff, INFINITY);
    for (int k = 2; k < 8; k++) out[k] = NAN;
    out[8] = out[9] = out[10] = 0.0;
    hint[0] = hint[1] = -1;
    return 1;
}

void solve_one(const TreeObject *TA, const TreeObject *TB, const double *Ta, const double *Tb,
                      double cutoff, int64_t *hint, double *out) {
    if (far_apart(TA, TB, Ta, Tb, cutoff, hint, out)) return;
    /* T_a_b = inv(T_world_a) T_world_b: R = Ra^T Rb, t = Ra^T (tb - ta) */
    Rel T;
    double dt[3] = {Tb[3] - Ta[3], Tb[7] - Ta[7], Tb[11] - Ta[11]};
    for (int i = 0; i < 3; i++) {
        for (int j = 0; j < 3; j++) {
            double s = Ta[0 * 4 + i] * Tb[0 * 4 + j] + Ta[1 * 4 + i] * Tb[1 * 4 + j] + Ta[2 * 4 + i] * Tb[2 * 4 + j];
            T.R[3 * i + j] = s;
            T.A[3 * i + j] = fabs(s);
        }
        T.t[i] = Ta[0 * 4 + i] * dt[0] + Ta[1 * 4 + i] * dt[1] + Ta[2 * 4 + i] * dt[2];
    }
    for (int j = 0; j < 3; j++) /* t_b_a = -R^T t_a_b = Rb^T (ta - tb) */
        T.tb[j] = -(Tb[0 * 4 + j] * dt[0] + Tb[1 * 4 + j] * dt[1] + Tb[2 * 4 + j] * dt[2]);
    double tn = fabs(T.t[0]) + fabs(T.t[1]) + fabs(T.t[2]);
    double tw = fabs(Ta[3]) + fabs(Ta[7]) + fabs(Ta[11]) + fabs(Tb[3]) + fabs(Tb[7]) + fabs(Tb[11]);
    T.slack = REL_EPS * (1.0 + TA->scale + TB->scale + tn + tw);

    Search S;
    double cut_in = isinf(cutoff) ? INFINITY : cutoff + REL_EPS * (1.0 + cutoff) + T.slack;
    S.best2 = isinf(cut_in) ? INFINITY : cut_in * cut_in;
    S.lbmin2 = INFINITY;
    S.bi = S.bj = -1;
    S.found = 0;

    /* warm start: the last closest pair under the new poses */
    int64_t hi_ = hint[0], hj = hint[1];
    if (hi_ >= 0 && hj >= 0 && hi_ < TA->n && hj < TB->n) {
        int32_t pi = TA->iperm[hi_], pj = TB->iperm[hj];
        const double *p = TA->pts + 3 * (size_t)pi, *q = TB->pts + 3 * (size_t)pj;
        const double *R = T.R;
        double qx = R[0] * q[0] + R[1] * q[1] + R[2] * q[2] + T.t[0];
        double qy = R[3] * q[0] + R[4] * q[1] + R[5] * q[2] + T.t[1];
        double qz = R[6] * q[0] + R[7] * q[1] + R[8] * q[2] + T.t[2];
        double dx = p[0] - qx, dy = p[1] - qy, dz = p[2] - qz;
        double d2 = dx * dx + dy * dy + dz * dz;
        if (d2 < S.best2) {
            S.best2 = d2;
            S.bi = pi;
            S.bj = pj;
            S.found = 1;
        }
    }

    search_pair(TA, TB, &T, &S);

    if (S.found) {
        const double *p = TA->pts + 3 * (size_t)S.bi, *q = TB->pts + 3 * (size_t)S.bj;
        double pa[3], pb[3], v[3];
        for (int k = 0; k < 3; k++) {
            pa[k] = Ta[4 * k] * p[0] + Ta[4 * k + 1] * p[1] + Ta[4 * k + 2] * p[2] + Ta[4 * k + 3];
            pb[k] = Tb[4 * k] * q[0] + Tb[4 * k + 1] * q[1] + Tb[4 * k + 2] * q[2] + Tb[4 * k + 3];
            v[k] = pa[k] - pb[k];
        }
        double d = sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
        /* d <= cutoff, or above it by no more than the rounding margin: the
         * true distance may be <= cutoff, so never call such a pair clear */
        if (d <= cut_in) {
            out[0] = d;
            out[1] = d;
            for (int k = 0; k < 3; k++) {
                out[2 + k] = pa[k];
                out[5 + k] = pb[k];
                out[8 + k] = d > 0.0 ? v[k] / d : 0.0;
            }
            hint[0] = TA->perm[S.bi];
            hint[1] = TB->perm[S.bj];
            if (TA->parts || TB->parts) penetration(TA, TB, Ta, Tb, &T, out);
            return;
        }
        /* (not reached in practice: local and world distances differ by less
         * than the margin) the exact minimum d is the tightest lower bound */
        S.lbmin2 = d * d;
    }
    out[0] = INFINITY;
    {
        double lb = sqrt(S.lbmin2);
        out[1] = lb > cutoff ? lb : nextafter(cutoff, INFINITY);
    }
    for (int k = 2; k < 8; k++) out[k] = NaN_;
    out[8] = out[9] = out[10] = 0.0;
    hint[0] = -1;
    hint[1] = -1;
    if (TA->parts || TB->parts) penetration(TA, TB, Ta, Tb, &T, out);
}

typedef struct {
    TreeObject *const *trees;
    const double *Ta, *Tb;
    Py_ssize_t sa, sb;
    const double *cut;
    int64_t *hints;
    double *out;
} PairsJob;

static void pair_task(void *ctx, Py_ssize_t k) {
    const PairsJob *J = ctx;
    solve_one(J->trees[2 * k], J->trees[2 * k + 1], J->Ta + J->sa * k, J->Tb + J->sb * k, J->cut[k],
              J->hints + 2 * k, J->out + 11 * k);
}

void solve_pairs(TreeObject *const *trees, const double *Ta, Py_ssize_t stride_a, const double *Tb,
                 Py_ssize_t stride_b, const double *cut, int64_t *hints, double *out, Py_ssize_t m) {
    PairsJob J = {trees, Ta, Tb, stride_a, stride_b, cut, hints, out};
    pool_run(pair_task, &J, m);
}

/* ---------------------------------------------------------------- batches */
typedef struct {
    TreeObject *const *trees;
    const double *stack; /* (k, S, 4, 4) */
    Py_ssize_t S, k, m, cols, blocks;
    const int64_t *ia, *ib;
    const double *cut;
    const int64_t *hints0; /* (m, 2) warm starts of every block's first configuration */
    int64_t *hints_last;   /* (m, 2) written by the block holding the last configuration */
    double *out;           /* (k, m, cols) */
} BatchJob;

static void batch_task(void *ctx, Py_ssize_t blk) {
    const BatchJob *J = ctx;
    Py_ssize_t c0 = J->k * blk / J->blocks, c1 = J->k * (blk + 1) / J->blocks;
    int64_t small_h[64];
    int64_t *h = 2 * J->m <= 64 ? small_h : malloc(sizeof(int64_t) * 2 * (size_t)J->m);
    if (!h) h = J->hints_last; /* out of memory: share (any hint is valid, races cost nothing) */
    if (h != J->hints_last) memcpy(h, J->hints0, sizeof(int64_t) * 2 * (size_t)J->m);
    double row[11];
    for (Py_ssize_t c = c0; c < c1; c++) { /* consecutive configurations warm-start each other */
        const double *T = J->stack + 16 * J->S * c;
        for (Py_ssize_t p = 0; p < J->m; p++) {
            double *o = J->out + J->cols * (J->m * c + p);
            double *dst = J->cols == 11 ? o : row;
            solve_one(J->trees[2 * p], J->trees[2 * p + 1], T + 16 * J->ia[p], T + 16 * J->ib[p], J->cut[p], h + 2 * p,
                      dst);
            if (dst == row) memcpy(o, row, sizeof(double) * (size_t)J->cols);
        }
    }
    if (c1 == J->k && h != J->hints_last) memcpy(J->hints_last, h, sizeof(int64_t) * 2 * (size_t)J->m);
    if (h != small_h && h != J->hints_last) free(h);
}

const char query_batch_doc[] =
    "query_batch(trees_a, trees_b, stack, slots, idx_a, idx_b, cutoff, hints, out) -> None\n\n"
    "query_pairs for k configurations of the same m pairs in one call.\n\n"
    "stack : C-contiguous float64 (k * slots, 4, 4): configuration c's poses are rows\n"
    "    c * slots ... (c + 1) * slots - 1 (T_world_<slot>); checked by the caller.\n"
    "idx_a, idx_b : int64 (m,), each pair's slots, 0 <= idx < slots.\n"
    "cutoff : float64 (m,) as in query_pairs.\n"
    "hints : int64 (m, 2): warm starts of the first configuration, written with the last\n"
    "    configuration's closest pairs. Each block of consecutive configurations starts\n"
    "    from them and then warm-starts from its previous configuration.\n"
    "out : float64 (k * m, cols), cols 11 (query_pairs' rows) or 2 ([distance,\n"
    "    lower_bound]); row c * m + p is pair p at configuration c.\n"
    "The GIL is released; configurations are shared by the kernel's threads.";

PyObject *query_batch(PyObject *mod, PyObject *args) {
    PyObject *la, *lb, *ost, *oia, *oib, *ocut, *ohint, *oout;
    Py_ssize_t S;
    if (!PyArg_ParseTuple(args, "OOOnOOOOO:query_batch", &la, &lb, &ost, &S, &oia, &oib, &ocut, &ohint, &oout))
        return NULL;
    if (!(PyList_Check(la) || PyTuple_Check(la)) || !(PyList_Check(lb) || PyTuple_Check(lb))) {
        PyErr_SetString(PyExc_TypeError, "query_batch: trees_a, trees_b: expected lists or tuples of Tree");
        return NULL;
    }
    Py_ssize_t m = PySequence_Fast_GET_SIZE(la);
    if (PySequence_Fast_GET_SIZE(lb) != m || S < 1) {
        PyErr_SetString(PyExc_ValueError, "query_batch: expected as many trees_b as trees_a, and slots >= 1");
        return NULL;
    }
    Py_buffer bst, bia, bib, bcut, bh, bout;
    int have[6] = {0};
    Py_buffer *all[6] = {&bst, &bia, &bib, &bcut, &bh, &bout};
    static const Py_ssize_t t2[1] = {2};
    PyObject *result = NULL;
    TreeObject **trees = NULL;
    if (PyObject_GetBuffer(ost, &bst, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return NULL;
    have[0] = 1;
    if (!format_is(bst.format, 'd', 0) || bst.itemsize != 8 || bst.ndim != 3 || bst.shape[1] != 4 ||
        bst.shape[2] != 4 || bst.shape[0] % S != 0) {
        PyErr_Format(PyExc_ValueError, "query_batch: stack: expected float64 (k * %zd, 4, 4)", S);
        goto done;
    }
    Py_ssize_t k = bst.shape[0] / S;
    Py_ssize_t cols = -1;
    if (get_array(oia, &bia, &have[1], "idx_a", 1, 0, 1, NULL, m) < 0 ||
        get_array(oib, &bib, &have[2], "idx_b", 1, 0, 1, NULL, m) < 0 ||
        get_array(ocut, &bcut, &have[3], "cutoff", 0, 0, 1, NULL, m) < 0 ||
        get_array(ohint, &bh, &have[4], "hints", 1, 1, 2, t2, m) < 0)
        goto done;
    if (PyObject_GetBuffer(oout, &bout, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) < 0) goto done;
    have[5] = 1;
    if (format_is(bout.format, 'd', 0) && bout.itemsize == 8 && bout.ndim == 2 && bout.shape[0] == k * m)
        cols = bout.shape[1];
    if (cols != 11 && cols != 2) {
        PyErr_Format(PyExc_ValueError, "query_batch: out: expected a writable float64 (%zd, 11) or (%zd, 2) array",
                     k * m, k * m);
        goto done;
    }
    const int64_t *ia = bia.buf, *ib = bib.buf;
    const double *cut = bcut.buf;
    for (Py_ssize_t p = 0; p < m; p++) {
        if (ia[p] < 0 || ia[p] >= S || ib[p] < 0 || ib[p] >= S) {
            PyErr_Format(PyExc_ValueError, "query_batch: idx_a / idx_b[%zd]: expected 0..%zd", p, S - 1);
            goto done;
        }
        if (!(cut[p] >= 0.0)) {
            PyErr_Format(PyExc_ValueError, "query_batch: cutoff[%zd]: expected a number >= 0 (inf allowed)", p);
            goto done;
        }
    }
    trees = PyMem_Malloc(sizeof(TreeObject *) * (2 * (size_t)m + 1));
    if (!trees) {
        PyErr_NoMemory();
        goto done;
    }
    PyObject **xa = PySequence_Fast_ITEMS(la), **xb = PySequence_Fast_ITEMS(lb);
    for (Py_ssize_t p = 0; p < m; p++) {
        PyObject *x = xa[p], *y = xb[p];
        if (!PyObject_TypeCheck(x, &TreeType) || !PyObject_TypeCheck(y, &TreeType) ||
            ((TreeObject *)x)->nodes == NULL || ((TreeObject *)y)->nodes == NULL) {
            PyErr_Format(PyExc_TypeError, "query_batch: trees[%zd]: expected initialised Trees", p);
            for (Py_ssize_t q = 0; q < 2 * p; q++) Py_DECREF(trees[q]);
            goto done;
        }
        Py_INCREF(x);
        Py_INCREF(y);
        trees[2 * p] = (TreeObject *)x;
        trees[2 * p + 1] = (TreeObject *)y;
    }
    int64_t *h = bh.buf;
    int64_t *h0 = PyMem_Malloc(sizeof(int64_t) * (2 * (size_t)m + 1));
    if (!h0) {
        PyErr_NoMemory();
    } else {
        memcpy(h0, h, sizeof(int64_t) * 2 * (size_t)m);
        /* a few blocks per thread balance the load; one thread: one block (one warm-start chain) */
        int threads_n = pool_threads();
        Py_ssize_t blocks = threads_n <= 1 ? 1 : 4 * threads_n;
        if (blocks > k) blocks = k;
        BatchJob J = {trees, bst.buf, S, k, m, cols, blocks > 0 ? blocks : 1, ia, ib, cut, h0, h, bout.buf};
        Py_BEGIN_ALLOW_THREADS
        if (k > 0) pool_run(batch_task, &J, J.blocks);
        Py_END_ALLOW_THREADS
        PyMem_Free(h0);
        result = Py_None;
        Py_INCREF(result);
    }
    for (Py_ssize_t q = 0; q < 2 * m; q++) Py_DECREF(trees[q]);
done:
    PyMem_Free(trees);
    for (int i = 0; i < 6; i++)
        if (have[i]) PyBuffer_Release(all[i]);
    return result;
}

const char query_pairs_doc[] = 
             "query_pairs(trees_a, trees_b, T_world_a, T_world_b, cutoff, hints, out) -> None\n\n"
             "Exact closest pair of m cloud pairs (dual-tree branch and bound).\n\n"
             "trees_a, trees_b : lists or tuples of m Tree.\n"
             "T_world_a, T_world_b : C-contiguous float64 (m, 4, 4), world <- local.\n"
             "cutoff : float64 (m,), metres, >= 0; inf = exact however far.\n"
             "hints : int64 (m, 2), read and written: original indices (i in a, j in b)\n"
             "    of the last closest pair, -1 = none. Indices out of range are ignored\n"
             "    (treated as no hint). On return: the new closest pair, or -1, -1 when\n"
             "    nothing lies within the cutoff.\n"
             "out : float64 (m, 11), written: [distance, lower_bound, pa_world(3),\n"
             "    pb_world(3), dir_world(3)]. Within cutoff: distance = lower_bound = d\n"
             "    = |pa - pb|, dir = (pa - pb) / d (zeros if d == 0). Beyond: distance\n"
             "    inf, points NaN, dir 0, lower_bound a proven bound > cutoff.\n"
             "The GIL is released during the computation.";

PyObject *query_pairs(PyObject *mod, PyObject *args) {
    PyObject *la, *lb, *oTa, *oTb, *ocut, *ohint, *oout;
    if (!PyArg_ParseTuple(args, "OOOOOOO:query_pairs", &la, &lb, &oTa, &oTb, &ocut, &ohint, &oout)) return NULL;
    if (!(PyList_Check(la) || PyTuple_Check(la)) || !(PyList_Check(lb) || PyTuple_Check(lb))) {
        PyErr_Format(PyExc_TypeError, "query_pairs: trees_a, trees_b: expected lists or tuples of Tree, got %.100s and %.100s",
                     Py_TYPE(la)->tp_name, Py_TYPE(lb)->tp_name);
        return NULL;
    }
    Py_ssize_t m = PySequence_Fast_GET_SIZE(la);
    if (PySequence_Fast_GET_SIZE(lb) != m) {
        PyErr_Format(PyExc_ValueError, "query_pairs: trees_b: expected %zd trees (as many as trees_a), got %zd", m,
                     PySequence_Fast_GET_SIZE(lb));
        return NULL;
    }
    Bufs B;
    memset(&B, 0, sizeof B);
    static const Py_ssize_t t44[2] = {4, 4}, t2[1] = {2}, t11[1] = {11};
    if (get_array(oTa, &B.Ta, &B.have[0], "T_world_a", 0, 0, 3, t44, m) < 0 ||
        get_array(oTb, &B.Tb, &B.have[1], "T_world_b", 0, 0, 3, t44, m) < 0 ||
        get_array(ocut, &B.cut, &B.have[2], "cutoff", 0, 0, 1, NULL, m) < 0 ||
        get_array(ohint, &B.hints, &B.have[3], "hints", 1, 1, 2, t2, m) < 0 ||
        get_array(oout, &B.out, &B.have[4], "out", 0, 1, 2, t11, m) < 0) {
        release_bufs(&B);
        return NULL;
    }
    const double *Ta = B.Ta.buf, *Tb = B.Tb.buf, *cut = B.cut.buf;
    for (Py_ssize_t k = 0; k < m; k++) {
        for (int e = 0; e < 16; e++) {
            if (!isfinite(Ta[16 * k + e]) || !isfinite(Tb[16 * k + e])) {
                PyErr_Format(PyExc_ValueError, "query_pairs: T_world_%c[%zd]: expected finite entries, got a non-finite value",
                             isfinite(Ta[16 * k + e]) ? 'b' : 'a', k);
                release_bufs(&B);
                return NULL;
            }
        }
        if (!(cut[k] >= 0.0)) {
            char *txt = PyOS_double_to_string(cut[k], 'r', 0, 0, NULL);
            PyErr_Format(PyExc_ValueError, "query_pairs: cutoff[%zd]: expected a number >= 0 (inf allowed), got %s", k,
                         txt ? txt : "?");
            PyMem_Free(txt);
            release_bufs(&B);
            return NULL;
        }
    }
    TreeObject *small[16];
    TreeObject **trees = small;
    if (2 * m > 16) {
        trees = PyMem_Malloc(sizeof(TreeObject *) * 2 * (size_t)m);
        if (!trees) {
            release_bufs(&B);
            return PyErr_NoMemory();
        }
    }
    PyObject **ia = PySequence_Fast_ITEMS(la), **ib = PySequence_Fast_ITEMS(lb);
    for (Py_ssize_t k = 0; k < m; k++) {
        PyObject *x = ia[k], *y = ib[k];
        if (!PyObject_TypeCheck(x, &TreeType) || !PyObject_TypeCheck(y, &TreeType) ||
            ((TreeObject *)x)->nodes == NULL || ((TreeObject *)y)->nodes == NULL) {
            int bad_a = !PyObject_TypeCheck(x, &TreeType) || ((TreeObject *)x)->nodes == NULL;
            PyErr_Format(PyExc_TypeError, "query_pairs: trees_%c[%zd]: expected an initialised Tree, got %.100s",
                         bad_a ? 'a' : 'b', k, Py_TYPE(bad_a ? x : y)->tp_name);
            for (Py_ssize_t q = 0; q < 2 * k; q++) Py_DECREF(trees[q]);
            if (trees != small) PyMem_Free(trees);
            release_bufs(&B);
            return NULL;
        }
        Py_INCREF(x);
        Py_INCREF(y);
        trees[2 * k] = (TreeObject *)x;
        trees[2 * k + 1] = (TreeObject *)y;
    }
    int64_t *hints = B.hints.buf;
    double *out = B.out.buf;
    Py_BEGIN_ALLOW_THREADS
    solve_pairs(trees, Ta, 16, Tb, 16, cut, hints, out, m);
    Py_END_ALLOW_THREADS
    for (Py_ssize_t q = 0; q < 2 * m; q++) Py_DECREF(trees[q]);
    if (trees != small) PyMem_Free(trees);
    release_bufs(&B);
    Py_RETURN_NONE;
}


#ifdef CLEARANCE_STATS
PyObject *search_stats(PyObject *mod, PyObject *noargs) {
    PyObject *r = Py_BuildValue("{sLsLsLsL}", "bounds", st_bounds, "pops", st_pops, "leaf_pairs", st_leafpairs,
                                "point_pairs", st_pointpairs);
    st_bounds = st_pops = st_leafpairs = st_pointpairs = 0;
    return r;
}
#endif
