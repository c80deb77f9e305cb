/* The kernel's query: exact closest pairs of posed trees by dual-tree branch and bound (see search.c). */
#ifndef CLEARANCE_SEARCH_H
#define CLEARANCE_SEARCH_H
#include "tree.h"

/* One pair: T_world_a, T_world_b row-major 4x4; cutoff (inf = exact); hint (2,) read and
 * written; out (11,) [distance, lower_bound, pa_world (3), pb_world (3), dir_world (3)]. */
void solve_one(const TreeObject *TA, const TreeObject *TB, const double *Ta, const double *Tb, double cutoff,
               int64_t *hint, double *out);

/* Validity of one pair: 1 when its distance is <= cutoff (a point pair within it, ties at the cutoff
 * included, or a point of one inside the other's solid), 0 when proven beyond it. The search stops at the
 * first point pair within the cutoff (not the closest) and proves the rest with bounds only: no distance
 * is computed. hint (2,) read and written: a point pair found within, kept when none is. */
int solve_within(const TreeObject *TA, const TreeObject *TB, const double *Ta, const double *Tb, double cutoff,
                 int64_t *hint);

/* Picks the leaf kernel for this CPU (AVX2 or portable); called once at module init. */
void search_init(void);

/* solve_one for m pairs, shared by the kernel's threads: pair k's poses at Ta + stride_a * k and
 * Tb + stride_b * k, hints + 2k, out + 11k. Call with the GIL released. */
void solve_pairs(TreeObject *const *trees, const double *Ta, Py_ssize_t stride_a, const double *Tb,
                 Py_ssize_t stride_b, const double *cut, int64_t *hints, double *out, Py_ssize_t m);

PyObject *query_batch(PyObject *mod, PyObject *args);
extern const char query_batch_doc[];
PyObject *query_pairs(PyObject *mod, PyObject *args);
extern const char query_pairs_doc[];
#ifdef CLEARANCE_STATS
PyObject *search_stats(PyObject *mod, PyObject *noargs);
#endif

#endif
