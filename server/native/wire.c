/*
 * WirePlan -- the collision server's distance hot path in one call.
 * One C unit of clearance.server.native._native (it uses Tree, solve_one and rigid_ok).
 *
 *   WirePlan(posed, unused, trees_a, trees_b, idx_a, idx_b, cutoff, hints, margins,
 *            names_a, names_b, scene_version, method, tol, max_t)
 *       One scene version's default query (the monitored pairs with their
 *       margins, method "fast") ready to run; built once per scene version by
 *       server/service/hotpath.py.
 *
 *   WirePlan.reply(data, t0) -> bytes | None
 *       data: a msgpack distance request. When it has the common shape
 *           {"poses": {name: {"T": {"dtype": "<f8", "shape": [4, 4],
 *                                   "data": <128 bytes>}}, ...}}
 *       naming exactly the posed clouds -- or {"robot": <its robot>, "q": [dof
 *       numbers]} (with an empty "poses" or none) once set_robot (a DH chain) or
 *       set_tree_robot (a URDF tree; q within its limits) was called, the poses
 *       then by forward kinematics in C --, every pose passes the rigid check and
 *       nothing else is in the map, the pairs are run and the msgpack reply is
 *       returned: byte for byte what the Python path writes
 *       (DistanceReply.from_table(...).encode()). Anything else --
 *       other keys (pairs, margin_m, exact, method), other array forms, another robot,
 *       a pose for a world-frame cloud, an unknown or missing name, a bad pose,
 *       malformed or trailing bytes -- returns None and the Python path answers
 *       it, with its error messages. So this decides nothing about validity;
 *       it only skips work. t0: time.perf_counter() when the request arrived
 *       (CLOCK_MONOTONIC on Linux), for the reply's server_s.
 *       A "request_id" (a uint) and a "state_stamp_s" (a finite number) may come
 *       with either shape: the reply echoes them and, with an id, carries
 *       "inputs_sha256", the hex sha256 of the inputs (proto/digest.py: the
 *       same bytes, hashed by Python's hashlib).
 *
 *   WirePlan.set_obstacle_speeds(speeds)
 *       Each pair's obstacle_speed_m_s (m floats >= 0; default 0.0), written in
 *       every reply (server/service/speeds.py computes them).
 *
 * Why in C: at 100 Hz every request finds cold caches, and the Python decode,
 * glue and encode around the kernel cost ~3x the kernel itself (README
 * "Figures", e2e profile). One call touches far less memory.
 */
#include "kinematics.h" /* first: Python.h before any system header */
#include "rigid.h"
#include "search.h"
#include "wire.h"

#include <time.h>

#define WIRE_SMALL 32 /* posed clouds / pairs handled with stack scratch */

/* The message schema's keys (proto/messages.py: DistanceRequest, DistanceReply, PairResult), in its
 * field order, which is the order the reply is written in; tests hold these equal to the schema. */
const char *const WIRE_REQUEST_KEYS[] = {"poses", "robot", "q", "request_id", "state_stamp_s", NULL};
const char *const WIRE_REPLY_KEYS[] = {"pairs", "scene_version", "compute_s", "server_s", "method", "min_distance_m",
                                       "request_id", "state_stamp_s", "inputs_sha256", NULL};
const char *const WIRE_PAIR_KEYS[] = {"a", "b", "distance_m", "lower_bound_m", "point_a_world", "point_b_world",
                                      "direction_world", "margin_m", "within_margin", "obstacle_speed_m_s", NULL};
enum { RQ_POSES, RQ_ROBOT, RQ_Q, RQ_ID, RQ_STAMP, RQ_COUNT };
/* RP_COUNT: the keys every reply has; the echo (id, stamp, sha256) follows only when asked for */
enum { RP_PAIRS, RP_VERSION, RP_COMPUTE, RP_SERVER, RP_METHOD, RP_MIN, RP_COUNT, RP_ID = RP_COUNT, RP_STAMP, RP_SHA };
enum { PR_A, PR_B, PR_D, PR_LB, PR_PA, PR_PB, PR_DIR, PR_MARGIN, PR_WITHIN, PR_SPEED, PR_COUNT };

PyObject *wire_keys(const char *const *keys) {
    Py_ssize_t n = 0;
    while (keys[n]) n++;
    PyObject *t = PyTuple_New(n);
    if (!t) return NULL;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *s = PyUnicode_FromString(keys[i]);
        if (!s) {
            Py_DECREF(t);
            return NULL;
        }
        PyTuple_SET_ITEM(t, i, s);
    }
    return t;
}

typedef struct {
    const char *s;
    Py_ssize_t n;
} WStr;

typedef struct {
    PyObject_HEAD
    Py_ssize_t k;         /* posed clouds; pose-stack slot k is the identity */
    Py_ssize_t e;         /* other moving clouds: a request may pose them (ignored) */
    Py_ssize_t m;         /* pairs */
    WStr *posed;          /* k + e names (utf-8): the posed clouds, then the unused ones */
    WStr *name_a, *name_b; /* m names each */
    char *strings;        /* one block holding every name and the method */
    TreeObject **trees;   /* 2m owned references: a0, b0, a1, b1, ... */
    Py_ssize_t *idx;      /* 2m stack slots: a0, b0, a1, b1, ... in [0, k] */
    double *cutoff;       /* m */
    double *margins;      /* m */
    double *speeds;       /* m: obstacle_speed_m_s per pair (set_obstacle_speeds; 0.0 by default) */
    Py_ssize_t *sorted;   /* k + e: the posed names' indices in sorted (byte) order, for the inputs' digest */
    Py_buffer hints;      /* int64 (m, 2), shared with the engine's plan */
    int have_hints;
    unsigned long long version;
    WStr method;
    double tol, max_t;
    Py_ssize_t reply_cap; /* upper bound of a reply's size, bytes */
    int ready;            /* __init__ completed (a failed one leaves the object unusable) */
    /* the robot of joint requests: has_robot = 0: none (they fall back); WIRE_DH: set_robot (a DH chain and
     * the crane's grabber); WIRE_TREE: set_tree_robot (a URDF tree, issue 16) */
    int has_robot;
    WStr robot;
    char *robot_name;
    Py_ssize_t dof;
    double T_base[16];     /* T_world_base, row-major */
    double *jc;            /* dof x (revolute, theta, d, a, cos alpha, sin alpha) */
    int *src;              /* k: DH frame (0..dof) posing each slot, or -1 = the grabber */
    Py_ssize_t yaw_joint;  /* the grabber's yaw follows this joint ... */
    double base_yaw;       /* ... plus the base's yaw */
    PyObject *ktree;       /* WIRE_TREE: the KinTree (owned); src[i] is the link posing slot i */
    double q_tol;          /* WIRE_TREE: tolerance of its limit check */
} WirePlanObject;

enum { WIRE_DH = 1, WIRE_TREE = 2 };
#define WIRE_TREE_SMALL 128 /* tree links handled with stack scratch */

/* ------------------------------------------------------------ msgpack reading */
typedef struct {
    const unsigned char *p, *end;
} Rd;

static int rd_be(Rd *r, int n, uint64_t *v) {
    if (r->end - r->p < n) return -1;
    uint64_t x = 0;
    for (int i = 0; i < n; i++) x = (x << 8) | r->p[i];
    r->p += n;
    *v = x;
    return 0;
}

/* a map / array header (fix, 16, 32) */
static int rd_head(Rd *r, int map, uint64_t *n) {
    if (r->p >= r->end) return -1;
    unsigned b = *r->p++;
    if (map ? (b & 0xf0) == 0x80 : (b & 0xf0) == 0x90) {
        *n = b & 0x0f;
        return 0;
    }
    if (b == (map ? 0xde : 0xdc)) return rd_be(r, 2, n);
    if (b == (map ? 0xdf : 0xdd)) return rd_be(r, 4, n);
    return -1;
}

static int rd_str(Rd *r, const unsigned char **s, uint64_t *n) {
    if (r->p >= r->end) return -1;
    unsigned b = *r->p++;
    if ((b & 0xe0) == 0xa0)
        *n = b & 0x1f;
    else if (b == 0xd9 ? rd_be(r, 1, n) : b == 0xda ? rd_be(r, 2, n) : b == 0xdb ? rd_be(r, 4, n) : -1)
        return -1;
    if ((uint64_t)(r->end - r->p) < *n) return -1;
    *s = r->p;
    r->p += *n;
    return 0;
}

static int rd_bin(Rd *r, const unsigned char **s, uint64_t *n) {
    if (r->p >= r->end) return -1;
    unsigned b = *r->p++;
    if (b == 0xc4 ? rd_be(r, 1, n) : b == 0xc5 ? rd_be(r, 2, n) : b == 0xc6 ? rd_be(r, 4, n) : -1) return -1;
    if ((uint64_t)(r->end - r->p) < *n) return -1;
    *s = r->p;
    r->p += *n;
    return 0;
}

/* a non-negative integer (positive fixint or uint 8..64) */
static int rd_uint(Rd *r, uint64_t *v) {
    if (r->p >= r->end) return -1;
    unsigned b = *r->p++;
    if (b < 0x80) {
        *v = b;
        return 0;
    }
    if (b >= 0xcc && b <= 0xcf) return rd_be(r, 1 << (b - 0xcc), v);
    return -1;
}

static int str_is(const unsigned char *s, uint64_t n, const char *lit) {
    size_t L = strlen(lit);
    return n == L && memcmp(s, lit, L) == 0;
}

/* {"dtype": "<f8", "shape": [4, 4], "data": <128 bytes>} in any key order -> M (row-major) */
static int rd_pose_array(Rd *r, double *M) {
    uint64_t n, len, v0, v1, dims;
    const unsigned char *s;
    int seen = 0;
    if (rd_head(r, 1, &n) < 0 || n != 3) return -1;
    for (int i = 0; i < 3; i++) {
        if (rd_str(r, &s, &len) < 0) return -1;
        if (str_is(s, len, "dtype")) {
            if ((seen & 1) || rd_str(r, &s, &len) < 0 || !str_is(s, len, "<f8")) return -1;
            seen |= 1;
        } else if (str_is(s, len, "shape")) {
            if ((seen & 2) || rd_head(r, 0, &dims) < 0 || dims != 2 || rd_uint(r, &v0) < 0 || rd_uint(r, &v1) < 0 ||
                v0 != 4 || v1 != 4)
                return -1;
            seen |= 2;
        } else if (str_is(s, len, "data")) {
            if ((seen & 4) || rd_bin(r, &s, &len) < 0 || len != 128) return -1;
            for (int e = 0; e < 16; e++) { /* little-endian float64, whatever the host */
                uint64_t bits = 0;
                for (int b = 7; b >= 0; b--) bits = (bits << 8) | s[8 * e + b];
                memcpy(M + e, &bits, 8);
            }
            seen |= 4;
        } else
            return -1;
    }
    return seen == 7 ? 0 : -1;
}

/* a msgpack number as a double: float64, float32 or an integer (as numpy's float64 conversion) */
static int rd_number(Rd *r, double *x) {
    if (r->p >= r->end) return -1;
    unsigned b = *r->p;
    uint64_t v;
    if (b == 0xcb || b == 0xca) {
        r->p++;
        if (rd_be(r, b == 0xcb ? 8 : 4, &v) < 0) return -1;
        if (b == 0xcb)
            memcpy(x, &v, 8);
        else {
            uint32_t w = (uint32_t)v;
            float f;
            memcpy(&f, &w, 4);
            *x = (double)f;
        }
        return 0;
    }
    if (b >= 0xe0) { /* negative fixint */
        r->p++;
        *x = (double)(int8_t)b;
        return 0;
    }
    if (b < 0x80) {
        r->p++;
        *x = (double)b;
        return 0;
    }
    return -1; /* wider integers, bools, ...: the Python path */
}

/* The stack slot of posed name j: the posed clouds at 0..k-1, the identity at k, the unused ones after it. */
static inline Py_ssize_t pose_slot(const WirePlanObject *self, Py_ssize_t j) { return j < self->k ? j : j + 1; }

/* {"poses": ...} map: poses into stack[0..k) (slot order of self->posed); 0, or -1 = not the
 * common shape. Poses of the unused clouds (self->posed[k..k+e)) are read into slots k+1.. (for
 * the inputs' digest only; no pair uses them, as on the Python path). need_all: every posed cloud
 * must have a pose (else none may: joint requests). */
static int rd_poses(const WirePlanObject *self, Rd *r, double *stack, unsigned char *have, int need_all) {
    uint64_t np_, len;
    const unsigned char *s;
    const Py_ssize_t k = self->k, ke = self->k + self->e;
    if (rd_head(r, 1, &np_) < 0) return -1;
    if (need_all ? (np_ < (uint64_t)k || np_ > (uint64_t)ke) : np_ != 0) return -1;
    memset(have, 0, (size_t)ke);
    for (uint64_t i = 0; i < np_; i++) {
        if (rd_str(r, &s, &len) < 0) return -1;
        Py_ssize_t slot = -1;
        for (Py_ssize_t j = 0; j < ke; j++)
            if ((uint64_t)self->posed[j].n == len && memcmp(self->posed[j].s, s, (size_t)len) == 0) {
                slot = j;
                break;
            }
        if (slot < 0 || have[slot]) return -1; /* a world-frame / unknown name, or a duplicate */
        have[slot] = 1;
        uint64_t nt;
        if (rd_head(r, 1, &nt) < 0 || nt != 1 || rd_str(r, &s, &len) < 0 || !str_is(s, len, "T")) return -1;
        if (rd_pose_array(r, stack + 16 * pose_slot(self, slot)) < 0) return -1;
    }
    for (Py_ssize_t j = 0; need_all && j < k; j++)
        if (!have[j]) return -1; /* a posed cloud without a pose */
    return 0;
}

/* Forward kinematics of the plan's robot into stack[0..k): a URDF tree by tree_frames (as
 * server/model/tree_kinematics.py calls it); -1 out of memory. */
static int tree_robot_poses(const WirePlanObject *self, const double *q, double *stack) {
    const KTree *t = &((KinTreeObject *)self->ktree)->t;
    double small[16 * WIRE_TREE_SMALL], *F = small;
    if (t->n > WIRE_TREE_SMALL && !(F = PyMem_Malloc(16 * sizeof(double) * (size_t)t->n))) return -1;
    tree_frames(t, q, F); /* the one FK of URDF robots on every path (kinematics.c) */
    for (Py_ssize_t i = 0; i < self->k; i++) memcpy(stack + 16 * i, F + 16 * self->src[i], 16 * sizeof(double));
    if (F != small) PyMem_Free(F);
    return 0;
}

/* Forward kinematics of the plan's robot into stack[0..k): dh_frames, as
 * server/model/kinematics.py's frame_poses calls it, and its _grabber_pose; a tree robot above. */
static int robot_poses(const WirePlanObject *self, const double *q, double *stack) {
    if (self->has_robot == WIRE_TREE) return tree_robot_poses(self, q, stack);
    double F[16 * (WIRE_SMALL + 1)]; /* DH frames 0..dof (set_robot bounds dof) */
    dh_frames(self->T_base, self->jc, self->dof, q, F); /* the one FK of every path (kinematics.c) */
    for (Py_ssize_t i = 0; i < self->k; i++) {
        double *out = stack + 16 * i;
        if (self->src[i] >= 0) {
            memcpy(out, F + 16 * self->src[i], 16 * sizeof(double));
            continue;
        }
        const double *tcp = F + 16 * self->dof; /* the grabber: at the TCP, yawing with the slew */
        double yaw = self->base_yaw + q[self->yaw_joint];
        double c = cos(yaw), s = sin(yaw);
        const double G[16] = {c, -s, 0.0, tcp[3], s, c, 0.0, tcp[7], 0.0, 0.0, 1.0, tcp[11], 0, 0, 0, 1};
        memcpy(out, G, sizeof G);
    }
    return 0;
}

/* What a request asked besides its poses: the joints of a joint request, and the echo. */
typedef struct {
    int joints;           /* a joint request: q[0..dof) */
    double q[WIRE_SMALL];
    int has_id, has_stamp;
    uint64_t id;
    double stamp;
} WireAsk;

/* One key's value of the request map; 0, or -1 = not the common shape. */
static int rd_field(const WirePlanObject *self, Rd *r, int key, double *stack, unsigned char *have, WireAsk *ask,
                    const unsigned char **poses_at) {
    uint64_t len, nq;
    const unsigned char *s;
    switch (key) {
    case RQ_POSES:
        *poses_at = r->p;
        if (rd_poses(self, r, stack, have, 1) < 0) { /* not a full pose set: maybe empty (joints) */
            Rd again = {*poses_at, r->end};
            if (rd_poses(self, &again, stack, have, 0) < 0) return -1;
            r->p = again.p;
            *poses_at = NULL; /* empty */
        }
        return 0;
    case RQ_ROBOT:
        return rd_str(r, &s, &len) < 0 || !self->has_robot || (uint64_t)self->robot.n != len ||
                       memcmp(self->robot.s, s, (size_t)len) != 0
                   ? -1
                   : 0;
    case RQ_Q:
        if (rd_head(r, 0, &nq) < 0 || !self->has_robot || nq != (uint64_t)self->dof) return -1;
        for (uint64_t j = 0; j < nq; j++)
            if (rd_number(r, ask->q + j) < 0 || !isfinite(ask->q[j])) return -1;
        /* a URDF robot's limits: outside them the Python path says which joint */
        if (self->has_robot == WIRE_TREE && !tree_q_within(&((KinTreeObject *)self->ktree)->t, ask->q, self->q_tol))
            return -1;
        return 0;
    case RQ_ID:
        ask->has_id = 1;
        return rd_uint(r, &ask->id);
    case RQ_STAMP: /* a non-finite stamp: the Python path refuses it */
        ask->has_stamp = 1;
        return rd_number(r, &ask->stamp) < 0 || !isfinite(ask->stamp) ? -1 : 0;
    }
    return -1;
}

/* The whole request: poses only, or the plan's robot with its joints (and an empty poses map); each with an
 * optional request id and state stamp. */
static int rd_request(const WirePlanObject *self, Rd *r, double *stack, unsigned char *have, WireAsk *ask) {
    uint64_t n, len;
    const unsigned char *s;
    int seen[RQ_COUNT] = {0};
    if (rd_head(r, 1, &n) < 0 || n < 1 || n > RQ_COUNT) return -1;
    const unsigned char *poses_at = NULL; /* set when the poses map is a full pose set */
    memset(have, 0, (size_t)(self->k + self->e));
    for (uint64_t i = 0; i < n; i++) {
        if (rd_str(r, &s, &len) < 0) return -1;
        int key = -1;
        for (int j = 0; j < RQ_COUNT; j++)
            if (str_is(s, len, WIRE_REQUEST_KEYS[j])) key = j;
        if (key < 0 || seen[key]++ || rd_field(self, r, key, stack, have, ask, &poses_at) < 0) return -1;
    }
    if (r->p != r->end) return -1;
    if (seen[RQ_ROBOT] || seen[RQ_Q]) {
        if (!(seen[RQ_ROBOT] && seen[RQ_Q]) || poses_at != NULL) return -1; /* joints with poses: the Python path */
        ask->joints = 1;
        return robot_poses(self, ask->q, stack);
    }
    if (!seen[RQ_POSES]) return -1;
    return poses_at != NULL || self->k == 0 ? 0 : -1;
}

/* ------------------------------------------------------------ the inputs' digest (proto/digest.py) */
static PyObject *sha256_of; /* hashlib.sha256, imported on first use */

static unsigned char *put_le(unsigned char *p, uint64_t v, int n) {
    for (int i = 0; i < n; i++, v >>= 8) *p++ = (unsigned char)(v & 0xff);
    return p;
}

static unsigned char *put_f64(unsigned char *p, double x) {
    uint64_t bits;
    memcpy(&bits, &x, 8);
    return put_le(p, bits, 8);
}

static unsigned char *put_bytes(unsigned char *p, const void *s, size_t n) {
    memcpy(p, s, n);
    return p + n;
}

/* The hex sha256 of the request's inputs into hex[64]: the robot and q of a joint request, then every pose
 * given, in sorted name order. 0, or -1 with a Python error. */
static int inputs_sha256(const WirePlanObject *self, const double *stack, const unsigned char *have,
                         const WireAsk *ask, char *hex) {
    const Py_ssize_t ke = self->k + self->e;
    size_t cap = 16 + (size_t)self->robot.n + 8 * WIRE_SMALL + 16;
    for (Py_ssize_t j = 0; j < ke; j++) cap += 6 + (size_t)self->posed[j].n + 128;
    unsigned char small[4096], *buf = small;
    if (cap > sizeof small && !(buf = PyMem_Malloc(cap))) {
        PyErr_NoMemory();
        return -1;
    }
    unsigned char *p = buf;
    if (ask->joints) {
        p = put_bytes(p, "robot", 6); /* with its NUL */
        p = put_bytes(p, self->robot.s, (size_t)self->robot.n);
        *p++ = 0;
        p = put_bytes(p, "q", 2);
        p = put_le(p, (uint64_t)self->dof, 4);
        for (Py_ssize_t j = 0; j < self->dof; j++) p = put_f64(p, ask->q[j]);
    }
    for (Py_ssize_t i = 0; i < ke; i++) {
        Py_ssize_t j = self->sorted[i];
        if (!have[j]) continue;
        p = put_bytes(p, "pose", 5);
        p = put_bytes(p, self->posed[j].s, (size_t)self->posed[j].n);
        *p++ = 0;
        const double *T = stack + 16 * pose_slot(self, j);
        for (int e = 0; e < 16; e++) p = put_f64(p, T[e]);
    }
    PyObject *data = PyBytes_FromStringAndSize((const char *)buf, p - buf), *h = NULL, *dig = NULL;
    if (buf != small) PyMem_Free(buf);
    int rc = -1;
    if (!data) return -1;
    if (!sha256_of) {
        PyObject *mod = PyImport_ImportModule("hashlib");
        if (mod) {
            sha256_of = PyObject_GetAttrString(mod, "sha256");
            Py_DECREF(mod);
        }
    }
    if (sha256_of && (h = PyObject_CallOneArg(sha256_of, data)) && (dig = PyObject_CallMethod(h, "digest", NULL)) &&
        PyBytes_Check(dig) && PyBytes_GET_SIZE(dig) == 32) {
        static const char X[] = "0123456789abcdef";
        const unsigned char *d = (const unsigned char *)PyBytes_AS_STRING(dig);
        for (int i = 0; i < 32; i++) {
            hex[2 * i] = X[d[i] >> 4];
            hex[2 * i + 1] = X[d[i] & 15];
        }
        rc = 0;
    } else if (!PyErr_Occurred())
        PyErr_SetString(PyExc_RuntimeError, "WirePlan: hashlib.sha256 gave no 32-byte digest");
    Py_DECREF(data);
    Py_XDECREF(h);
    Py_XDECREF(dig);
    return rc;
}

/* ------------------------------------------------------------ msgpack writing */
/* The encodings msgpack-python's packb(use_bin_type=True) picks. */
static inline unsigned char *w_be(unsigned char *p, uint64_t v, int n) {
    for (int i = n - 1; i >= 0; i--) {
        p[i] = (unsigned char)(v & 0xff);
        v >>= 8;
    }
    return p + n;
}

static unsigned char *w_head(unsigned char *p, int map, uint64_t n) {
    if (n < 16) {
        *p++ = (unsigned char)((map ? 0x80 : 0x90) | n);
        return p;
    }
    if (n < 65536) {
        *p++ = map ? 0xde : 0xdc;
        return w_be(p, n, 2);
    }
    *p++ = map ? 0xdf : 0xdd;
    return w_be(p, n, 4);
}

static unsigned char *w_str(unsigned char *p, const char *s, Py_ssize_t n) {
    if (n < 32)
        *p++ = (unsigned char)(0xa0 | n);
    else if (n < 256) {
        *p++ = 0xd9;
        *p++ = (unsigned char)n;
    } else if (n < 65536) {
        *p++ = 0xda;
        p = w_be(p, (uint64_t)n, 2);
    } else {
        *p++ = 0xdb;
        p = w_be(p, (uint64_t)n, 4);
    }
    memcpy(p, s, (size_t)n);
    return p + n;
}

#define W_KEY(p, keys, i) w_str((p), (keys)[i], (Py_ssize_t)strlen((keys)[i]))

static unsigned char *w_f64(unsigned char *p, double x) {
    uint64_t bits;
    memcpy(&bits, &x, 8);
    *p++ = 0xcb;
    return w_be(p, bits, 8);
}

static unsigned char *w_uint(unsigned char *p, unsigned long long v) {
    if (v < 128) {
        *p++ = (unsigned char)v;
        return p;
    }
    if (v < 256) {
        *p++ = 0xcc;
        return w_be(p, v, 1);
    }
    if (v < 65536) {
        *p++ = 0xcd;
        return w_be(p, v, 2);
    }
    if (v < 4294967296ULL) {
        *p++ = 0xce;
        return w_be(p, v, 4);
    }
    *p++ = 0xcf;
    return w_be(p, v, 8);
}

static double mono_s(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

/* ------------------------------------------------------------------- type */
static int wstr_cmp(const WStr *x, const WStr *y) {
    Py_ssize_t n = x->n < y->n ? x->n : y->n;
    int c = memcmp(x->s, y->s, (size_t)n);
    return c ? c : (x->n > y->n) - (x->n < y->n);
}

static void WirePlan_dealloc(WirePlanObject *self) {
    if (self->trees) {
        for (Py_ssize_t i = 0; i < 2 * self->m; i++) Py_XDECREF(self->trees[i]);
        PyMem_Free(self->trees);
    }
    if (self->have_hints) PyBuffer_Release(&self->hints);
    PyMem_Free(self->posed);
    PyMem_Free(self->name_a);
    PyMem_Free(self->name_b);
    PyMem_Free(self->strings);
    PyMem_Free(self->idx);
    PyMem_Free(self->cutoff);
    PyMem_Free(self->margins);
    PyMem_Free(self->speeds);
    PyMem_Free(self->sorted);
    PyMem_Free(self->robot_name);
    PyMem_Free(self->jc);
    PyMem_Free(self->src);
    Py_XDECREF(self->ktree);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* utf-8 of str item i of seq, or NULL with an error */
static const char *wp_utf8(PyObject *seq, Py_ssize_t i, Py_ssize_t *n, const char *what) {
    PyObject *o = PySequence_Fast_GET_ITEM(seq, i);
    if (!PyUnicode_Check(o)) {
        PyErr_Format(PyExc_TypeError, "WirePlan: %s[%zd]: expected a str, got %.100s", what, i, Py_TYPE(o)->tp_name);
        return NULL;
    }
    return PyUnicode_AsUTF8AndSize(o, n);
}

static int WirePlan_init(WirePlanObject *self, PyObject *args, PyObject *kw) {
    PyObject *o_posed, *o_unused, *o_ta, *o_tb, *o_ia, *o_ib, *o_cut, *o_hints, *o_marg, *o_na, *o_nb, *o_method;
    unsigned long long version;
    double tol, max_t;
    if (kw && PyDict_GET_SIZE(kw)) {
        PyErr_SetString(PyExc_TypeError, "WirePlan: expected positional arguments only");
        return -1;
    }
    if (self->trees || self->ready) { /* also after a failed __init__: its arrays are half filled */
        PyErr_SetString(PyExc_RuntimeError, "WirePlan: already initialised");
        return -1;
    }
    if (!PyArg_ParseTuple(args, "OOOOOOOOOOOKUdd:WirePlan", &o_posed, &o_unused, &o_ta, &o_tb, &o_ia, &o_ib, &o_cut, &o_hints,
                          &o_marg, &o_na, &o_nb, &version, &o_method, &tol, &max_t))
        return -1;
    PyObject *seq[10] = {0};
    PyObject *src[10] = {o_posed, o_ta, o_tb, o_ia, o_ib, o_cut, o_marg, o_na, o_nb, o_unused};
    static const char *what[10] = {"posed", "trees_a", "trees_b", "idx_a", "idx_b", "cutoff", "margins", "names_a",
                                   "names_b", "unused"};
    int rc = -1;
    for (int i = 0; i < 10; i++)
        if (!(seq[i] = PySequence_Tuple(src[i]))) goto done; /* a copy: items cannot change under us */
    Py_ssize_t k = PySequence_Fast_GET_SIZE(seq[0]), m = PySequence_Fast_GET_SIZE(seq[1]);
    Py_ssize_t e = PySequence_Fast_GET_SIZE(seq[9]);
    for (int i = 2; i < 9; i++)
        if (PySequence_Fast_GET_SIZE(seq[i]) != m) {
            PyErr_Format(PyExc_ValueError, "WirePlan: %s: expected %zd items (one per pair), got %zd", what[i], m,
                         PySequence_Fast_GET_SIZE(seq[i]));
            goto done;
        }
    self->k = k;
    self->e = e;
    self->m = m;
    /* names and the method in one block */
    Py_ssize_t total = 0, n;
    for (Py_ssize_t i = 0; i < k + e; i++) {
        if (!wp_utf8(i < k ? seq[0] : seq[9], i < k ? i : i - k, &n, i < k ? "posed" : "unused")) goto done;
        total += n;
    }
    for (int s = 7; s <= 8; s++)
        for (Py_ssize_t i = 0; i < m; i++) {
            if (!wp_utf8(seq[s], i, &n, what[s])) goto done;
            total += n;
        }
    const char *meth = PyUnicode_AsUTF8AndSize(o_method, &n);
    if (!meth) goto done;
    total += n;
    self->strings = PyMem_Malloc((size_t)total + 1);
    self->posed = PyMem_Calloc((size_t)(k + e) + 1, sizeof(WStr));
    self->name_a = PyMem_Calloc((size_t)m + 1, sizeof(WStr));
    self->name_b = PyMem_Calloc((size_t)m + 1, sizeof(WStr));
    self->trees = PyMem_Calloc(2 * (size_t)m + 1, sizeof(TreeObject *));
    self->idx = PyMem_Calloc(2 * (size_t)m + 1, sizeof(Py_ssize_t));
    self->cutoff = PyMem_Calloc((size_t)m + 1, sizeof(double));
    self->margins = PyMem_Calloc((size_t)m + 1, sizeof(double));
    self->speeds = PyMem_Calloc((size_t)m + 1, sizeof(double));
    self->sorted = PyMem_Calloc((size_t)(k + e) + 1, sizeof(Py_ssize_t));
    if (!self->strings || !self->posed || !self->name_a || !self->name_b || !self->trees || !self->idx ||
        !self->cutoff || !self->margins || !self->speeds || !self->sorted) {
        PyErr_NoMemory();
        goto done;
    }
    char *w = self->strings;
    Py_ssize_t names_len = 0;
    for (Py_ssize_t i = 0; i < k + e; i++) {
        const char *u = wp_utf8(i < k ? seq[0] : seq[9], i < k ? i : i - k, &n, "posed");
        memcpy(w, u, (size_t)n);
        self->posed[i] = (WStr){w, n};
        w += n;
    }
    for (int s = 7; s <= 8; s++)
        for (Py_ssize_t i = 0; i < m; i++) {
            const char *u = wp_utf8(seq[s], i, &n, what[s]);
            memcpy(w, u, (size_t)n);
            (s == 7 ? self->name_a : self->name_b)[i] = (WStr){w, n};
            w += n;
            names_len += n;
        }
    meth = PyUnicode_AsUTF8AndSize(o_method, &n);
    memcpy(w, meth, (size_t)n);
    self->method = (WStr){w, n};
    for (Py_ssize_t i = 0; i < k + e; i++) { /* insertion sort of the posed names, by bytes (as Python sorts ASCII) */
        Py_ssize_t j = i;
        for (; j > 0 && wstr_cmp(&self->posed[self->sorted[j - 1]], &self->posed[i]) > 0; j--)
            self->sorted[j] = self->sorted[j - 1];
        self->sorted[j] = i;
    }
    for (Py_ssize_t i = 0; i < m; i++) {
        for (int s = 0; s < 2; s++) {
            PyObject *t = PySequence_Fast_GET_ITEM(seq[1 + s], i);
            if (!PyObject_TypeCheck(t, &TreeType) || ((TreeObject *)t)->nodes == NULL) {
                PyErr_Format(PyExc_TypeError, "WirePlan: %s[%zd]: expected an initialised Tree, got %.100s", what[1 + s],
                             i, Py_TYPE(t)->tp_name);
                goto done;
            }
            Py_INCREF(t);
            self->trees[2 * i + s] = (TreeObject *)t;
            Py_ssize_t slot = PyLong_AsSsize_t(PySequence_Fast_GET_ITEM(seq[3 + s], i));
            if (slot == -1 && PyErr_Occurred()) goto done;
            if (slot < 0 || slot > k) {
                PyErr_Format(PyExc_ValueError, "WirePlan: %s[%zd]: expected a pose slot in [0, %zd], got %zd",
                             what[3 + s], i, k, slot);
                goto done;
            }
            self->idx[2 * i + s] = slot;
        }
        double c = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(seq[5], i));
        if (c == -1.0 && PyErr_Occurred()) goto done;
        double g = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(seq[6], i));
        if (g == -1.0 && PyErr_Occurred()) goto done;
        if (!(c >= 0.0)) {
            PyErr_Format(PyExc_ValueError, "WirePlan: cutoff[%zd]: expected a number >= 0", i);
            goto done;
        }
        self->cutoff[i] = c;
        self->margins[i] = g;
    }
    static const Py_ssize_t t2[1] = {2};
    if (get_array(o_hints, &self->hints, &self->have_hints, "hints", 1, 1, 2, t2, m) < 0) goto done;
    self->version = version;
    self->tol = tol;
    self->max_t = max_t;
    /* top level: map, 9 keys (<= 15 bytes each), 5 float64 / uint64, the method, a 64-byte digest;
     * per pair: map, 10 keys (<= 19 bytes each), 2 names, 11 float64 + margin + speed, 3 arrays, a bool */
    self->reply_cap = 400 + self->method.n + 5 + m * 320 + names_len + 10 * m;
    self->ready = 1;
    rc = 0;
done:
    for (int i = 0; i < 10; i++) Py_XDECREF(seq[i]);
    return rc;
}

PyDoc_STRVAR(WirePlan_reply_doc,
             "reply(data, t0) -> bytes | None\n\n"
             "The msgpack reply to a msgpack distance request of the common shape (only\n"
             "'poses', each the 4x4 '<f8' array map, naming exactly the posed clouds, all\n"
             "proper rigid transforms); None for any other request (the Python path answers\n"
             "it). t0: time.perf_counter() at arrival, for server_s. GIL released while the\n"
             "pairs run.");

static PyObject *WirePlan_reply(WirePlanObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2) {
        PyErr_Format(PyExc_TypeError, "WirePlan.reply: expected 2 arguments (data, t0), got %zd", nargs);
        return NULL;
    }
    if (!self->ready) {
        PyErr_SetString(PyExc_RuntimeError, "WirePlan.reply: not initialised");
        return NULL;
    }
    double t0 = PyFloat_AsDouble(args[1]);
    if (t0 == -1.0 && PyErr_Occurred()) return NULL;
    if (!PyBytes_Check(args[0])) Py_RETURN_NONE;
    const Py_ssize_t k = self->k, m = self->m, ke = self->k + self->e;
    /* the pose stack: k posed slots, the identity, then the e unused ones (poses a request may carry) */
    double small_stack[16 * (WIRE_SMALL + 1)], small_T[32 * WIRE_SMALL], small_out[11 * WIRE_SMALL];
    unsigned char small_have[WIRE_SMALL];
    double *stack = small_stack, *T = small_T, *out = small_out;
    unsigned char *have = small_have;
    void *heap = NULL;
    WireAsk ask = {0};
    char sha[64];
    if (ke > WIRE_SMALL || m > WIRE_SMALL) {
        size_t bytes = sizeof(double) * (16 * ((size_t)ke + 1) + 32 * (size_t)m + 11 * (size_t)m) + (size_t)ke + 1;
        if (!(heap = PyMem_Malloc(bytes))) return PyErr_NoMemory();
        stack = heap;
        T = stack + 16 * ((size_t)ke + 1);
        out = T + 32 * (size_t)m;
        have = (unsigned char *)(out + 11 * (size_t)m);
    }
    PyObject *result = NULL;
    Rd r = {(const unsigned char *)PyBytes_AS_STRING(args[0]),
            (const unsigned char *)PyBytes_AS_STRING(args[0]) + PyBytes_GET_SIZE(args[0])};
    if (rd_request(self, &r, stack, have, &ask) < 0) goto fallback;
    double tc = mono_s();
    for (Py_ssize_t i = 0; i < k; i++)
        if (!rigid_ok(stack + 16 * i, self->tol, self->max_t)) goto fallback;
    static const double I4[16] = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
    memcpy(stack + 16 * k, I4, sizeof I4);
    for (Py_ssize_t i = 0; i < m; i++) {
        memcpy(T + 32 * i, stack + 16 * self->idx[2 * i], 16 * sizeof(double));
        memcpy(T + 32 * i + 16, stack + 16 * self->idx[2 * i + 1], 16 * sizeof(double));
    }
    int64_t *hints = self->hints.buf;
    Py_BEGIN_ALLOW_THREADS
    solve_pairs(self->trees, T, 32, T + 16, 32, self->cutoff, hints, out, m);
    Py_END_ALLOW_THREADS
    double t1 = mono_s();
    if (ask.has_id && inputs_sha256(self, stack, have, &ask, sha) < 0) goto done;

    result = PyBytes_FromStringAndSize(NULL, self->reply_cap);
    if (!result) goto done;
    unsigned char *p = (unsigned char *)PyBytes_AS_STRING(result);
    double dmin = INFINITY;
    p = w_head(p, 1, RP_COUNT + 2 * ask.has_id + ask.has_stamp);
    p = W_KEY(p, WIRE_REPLY_KEYS, RP_PAIRS);
    p = w_head(p, 0, (uint64_t)m);
    for (Py_ssize_t i = 0; i < m; i++) {
        const double *o = out + 11 * i;
        double d = o[0];
        if (d < dmin) dmin = d;
        p = w_head(p, 1, PR_COUNT);
        p = W_KEY(p, WIRE_PAIR_KEYS, PR_A);
        p = w_str(p, self->name_a[i].s, self->name_a[i].n);
        p = W_KEY(p, WIRE_PAIR_KEYS, PR_B);
        p = w_str(p, self->name_b[i].s, self->name_b[i].n);
        p = W_KEY(p, WIRE_PAIR_KEYS, PR_D);
        p = w_f64(p, d);
        p = W_KEY(p, WIRE_PAIR_KEYS, PR_LB);
        p = w_f64(p, o[1]);
        for (int v = 0; v < 3; v++) { /* point_a_world, point_b_world, direction_world */
            p = W_KEY(p, WIRE_PAIR_KEYS, PR_PA + v);
            p = w_head(p, 0, 3);
            for (int c = 0; c < 3; c++) p = w_f64(p, o[2 + 3 * v + c]);
        }
        p = W_KEY(p, WIRE_PAIR_KEYS, PR_MARGIN);
        p = w_f64(p, self->margins[i]);
        p = W_KEY(p, WIRE_PAIR_KEYS, PR_WITHIN);
        *p++ = d <= self->margins[i] ? 0xc3 : 0xc2;
        p = W_KEY(p, WIRE_PAIR_KEYS, PR_SPEED);
        p = w_f64(p, self->speeds[i]);
    }
    p = W_KEY(p, WIRE_REPLY_KEYS, RP_VERSION);
    p = w_uint(p, self->version);
    p = W_KEY(p, WIRE_REPLY_KEYS, RP_COMPUTE);
    p = w_f64(p, t1 - tc);
    p = W_KEY(p, WIRE_REPLY_KEYS, RP_SERVER);
    p = w_f64(p, mono_s() - t0);
    p = W_KEY(p, WIRE_REPLY_KEYS, RP_METHOD);
    p = w_str(p, self->method.s, self->method.n);
    p = W_KEY(p, WIRE_REPLY_KEYS, RP_MIN);
    p = w_f64(p, dmin);
    if (ask.has_id) {
        p = W_KEY(p, WIRE_REPLY_KEYS, RP_ID);
        p = w_uint(p, ask.id);
    }
    if (ask.has_stamp) {
        p = W_KEY(p, WIRE_REPLY_KEYS, RP_STAMP);
        p = w_f64(p, ask.stamp);
    }
    if (ask.has_id) {
        p = W_KEY(p, WIRE_REPLY_KEYS, RP_SHA);
        p = w_str(p, sha, 64);
    }
    {
        Py_ssize_t used = (Py_ssize_t)(p - (unsigned char *)PyBytes_AS_STRING(result));
        if (used > self->reply_cap) Py_FatalError("WirePlan.reply: reply bound exceeded"); /* a bug, not input */
        _PyBytes_Resize(&result, used);
    }
    goto done;
fallback:
    result = Py_None;
    Py_INCREF(result);
done:
    PyMem_Free(heap);
    return result;
}

PyDoc_STRVAR(WirePlan_set_robot_doc,
             "set_robot(name, T_world_base, joint_consts, sources, yaw_joint, base_yaw_rad) -> None\n\n"
             "Answer joint requests ({'robot': name, 'q': [...]}, no poses) of this robot too.\n"
             "T_world_base: 16 floats, row-major. joint_consts: dof rows (revolute 1/0, theta,\n"
             "d, a, cos alpha, sin alpha) of the standard DH chain. sources: one per posed\n"
             "cloud, the DH frame (0..dof) posing it, or -1 for the grabber (at the TCP, yaw =\n"
             "base_yaw_rad + q[yaw_joint]). Called once, before the first reply.");

static PyObject *WirePlan_set_robot(WirePlanObject *self, PyObject *args) {
    PyObject *o_name, *o_base, *o_jc, *o_src;
    Py_ssize_t yaw_joint;
    double base_yaw;
    if (!PyArg_ParseTuple(args, "UOOOnd:set_robot", &o_name, &o_base, &o_jc, &o_src, &yaw_joint, &base_yaw)) return NULL;
    if (self->has_robot || !self->ready) {
        PyErr_SetString(PyExc_RuntimeError, "WirePlan.set_robot: expected an initialised plan without a robot");
        return NULL;
    }
    PyObject *base = NULL, *jc = NULL, *src = NULL, *ret = NULL;
    double *jcv = NULL;
    int *srcv = NULL;
    char *name = NULL;
    if (!(base = PySequence_Tuple(o_base)) || !(jc = PySequence_Tuple(o_jc)) || !(src = PySequence_Tuple(o_src)))
        goto out;
    Py_ssize_t dof = PySequence_Fast_GET_SIZE(jc);
    if (PySequence_Fast_GET_SIZE(base) != 16 || dof < 1 || dof > WIRE_SMALL || PySequence_Fast_GET_SIZE(src) != self->k ||
        yaw_joint < 0 || yaw_joint >= dof) {
        PyErr_Format(PyExc_ValueError, "WirePlan.set_robot: expected 16 base entries, 1..%d joints, %zd sources and "
                     "0 <= yaw_joint < dof; got %zd, %zd, %zd, %zd", WIRE_SMALL, self->k, PySequence_Fast_GET_SIZE(base),
                     dof, PySequence_Fast_GET_SIZE(src), yaw_joint);
        goto out;
    }
    jcv = PyMem_Malloc(sizeof(double) * 6 * (size_t)dof);
    srcv = PyMem_Malloc(sizeof(int) * ((size_t)self->k + 1));
    Py_ssize_t nlen;
    const char *u = PyUnicode_AsUTF8AndSize(o_name, &nlen);
    if (!u) goto out;
    name = PyMem_Malloc((size_t)nlen + 1);
    if (!jcv || !srcv || !name) {
        PyErr_NoMemory();
        goto out;
    }
    memcpy(name, u, (size_t)nlen);
    double T_base[16];
    for (int i = 0; i < 16; i++) {
        T_base[i] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(base, i));
        if (T_base[i] == -1.0 && PyErr_Occurred()) goto out;
    }
    for (Py_ssize_t j = 0; j < dof; j++) {
        PyObject *row = PySequence_Tuple(PySequence_Fast_GET_ITEM(jc, j));
        if (!row) goto out;
        if (PyTuple_GET_SIZE(row) != 6) {
            Py_DECREF(row);
            PyErr_Format(PyExc_ValueError, "WirePlan.set_robot: joint_consts[%zd]: expected 6 numbers", j);
            goto out;
        }
        for (int c = 0; c < 6; c++) {
            jcv[6 * j + c] = PyFloat_AsDouble(PyTuple_GET_ITEM(row, c));
            if (jcv[6 * j + c] == -1.0 && PyErr_Occurred()) {
                Py_DECREF(row);
                goto out;
            }
        }
        Py_DECREF(row);
    }
    for (Py_ssize_t i = 0; i < self->k; i++) {
        long v = PyLong_AsLong(PySequence_Fast_GET_ITEM(src, i));
        if (v == -1 && PyErr_Occurred()) goto out;
        if (v < -1 || v > dof) {
            PyErr_Format(PyExc_ValueError, "WirePlan.set_robot: sources[%zd]: expected -1..%zd, got %ld", i, dof, v);
            goto out;
        }
        srcv[i] = (int)v;
    }
    memcpy(self->T_base, T_base, sizeof T_base);
    self->jc = jcv;
    self->src = srcv;
    self->robot_name = name;
    jcv = NULL;
    srcv = NULL;
    name = NULL;
    self->robot = (WStr){self->robot_name, nlen};
    self->dof = dof;
    self->yaw_joint = yaw_joint;
    self->base_yaw = base_yaw;
    self->has_robot = WIRE_DH;
    ret = Py_None;
    Py_INCREF(ret);
out:
    Py_XDECREF(base);
    Py_XDECREF(jc);
    Py_XDECREF(src);
    PyMem_Free(jcv);
    PyMem_Free(srcv);
    PyMem_Free(name);
    return ret;
}

PyDoc_STRVAR(WirePlan_set_tree_robot_doc,
             "set_tree_robot(name, tree, sources, tol) -> None\n\n"
             "Answer joint requests ({'robot': name, 'q': [...]}, no poses) of this URDF robot too.\n"
             "tree: its KinTree (the one forward kinematics of the model, kept by reference).\n"
             "sources: one per posed cloud, the tree link (0..n-1) posing it. tol: a q outside\n"
             "[lower - tol, upper + tol] falls back (the Python path names the joint).\n"
             "Called once, before the first reply.");

static PyObject *WirePlan_set_tree_robot(WirePlanObject *self, PyObject *args) {
    PyObject *o_name, *o_tree, *o_src;
    double tol;
    if (!PyArg_ParseTuple(args, "UO!Od:set_tree_robot", &o_name, &KinTreeType, &o_tree, &o_src, &tol)) return NULL;
    const KTree *t = &((KinTreeObject *)o_tree)->t;
    if (self->has_robot || !self->ready || t->n == 0) {
        PyErr_SetString(PyExc_RuntimeError, "WirePlan.set_tree_robot: expected an initialised plan without a robot "
                        "and an initialised tree");
        return NULL;
    }
    if (t->dof < 1 || t->dof > WIRE_SMALL || !(tol >= 0.0)) {
        PyErr_Format(PyExc_ValueError, "WirePlan.set_tree_robot: expected 1..%d joints and tol >= 0, got %zd and %g",
                     WIRE_SMALL, t->dof, tol);
        return NULL;
    }
    PyObject *src = PySequence_Tuple(o_src), *ret = NULL;
    if (!src) return NULL;
    int *srcv = NULL;
    char *name = NULL;
    Py_ssize_t nlen;
    const char *u = PyUnicode_AsUTF8AndSize(o_name, &nlen);
    if (!u) goto out;
    if (PyTuple_GET_SIZE(src) != self->k) {
        PyErr_Format(PyExc_ValueError, "WirePlan.set_tree_robot: sources: expected %zd (one per posed cloud), got %zd",
                     self->k, PyTuple_GET_SIZE(src));
        goto out;
    }
    srcv = PyMem_Malloc(sizeof(int) * ((size_t)self->k + 1));
    name = PyMem_Malloc((size_t)nlen + 1);
    if (!srcv || !name) {
        PyErr_NoMemory();
        goto out;
    }
    for (Py_ssize_t i = 0; i < self->k; i++) {
        Py_ssize_t v = PyNumber_AsSsize_t(PyTuple_GET_ITEM(src, i), PyExc_OverflowError);
        if (v == -1 && PyErr_Occurred()) goto out;
        if (v < 0 || v >= t->n) {
            PyErr_Format(PyExc_ValueError, "WirePlan.set_tree_robot: sources[%zd]: expected a link 0..%zd, got %zd", i,
                         t->n - 1, v);
            goto out;
        }
        srcv[i] = (int)v;
    }
    memcpy(name, u, (size_t)nlen);
    Py_INCREF(o_tree);
    self->ktree = o_tree;
    self->src = srcv;
    self->robot_name = name;
    srcv = NULL;
    name = NULL;
    self->robot = (WStr){self->robot_name, nlen};
    self->dof = t->dof;
    self->q_tol = tol;
    self->has_robot = WIRE_TREE;
    ret = Py_None;
    Py_INCREF(ret);
out:
    Py_DECREF(src);
    PyMem_Free(srcv);
    PyMem_Free(name);
    return ret;
}

PyDoc_STRVAR(WirePlan_set_obstacle_speeds_doc,
             "set_obstacle_speeds(speeds) -> None\n\n"
             "Each pair's obstacle_speed_m_s in the replies (m numbers >= 0, m/s; 0.0 until set).\n"
             "Called before the first reply.");

static PyObject *WirePlan_set_obstacle_speeds(WirePlanObject *self, PyObject *arg) {
    if (!self->ready) {
        PyErr_SetString(PyExc_RuntimeError, "WirePlan.set_obstacle_speeds: not initialised");
        return NULL;
    }
    PyObject *seq = PySequence_Tuple(arg);
    if (!seq) return NULL;
    if (PyTuple_GET_SIZE(seq) != self->m) {
        PyErr_Format(PyExc_ValueError, "WirePlan.set_obstacle_speeds: expected %zd speeds (one per pair), got %zd",
                     self->m, PyTuple_GET_SIZE(seq));
        Py_DECREF(seq);
        return NULL;
    }
    for (Py_ssize_t i = 0; i < self->m; i++) {
        double v = PyFloat_AsDouble(PyTuple_GET_ITEM(seq, i));
        if ((v == -1.0 && PyErr_Occurred()) || !(isfinite(v) && v >= 0.0)) {
            if (!PyErr_Occurred())
                PyErr_Format(PyExc_ValueError, "WirePlan.set_obstacle_speeds: speeds[%zd]: expected a finite number >= 0",
                             i);
            Py_DECREF(seq);
            return NULL;
        }
        self->speeds[i] = v;
    }
    Py_DECREF(seq);
    Py_RETURN_NONE;
}

static PyObject *WirePlan_get_robot(WirePlanObject *self, void *c) {
    if (!self->has_robot) Py_RETURN_NONE;
    return PyUnicode_FromStringAndSize(self->robot.s, self->robot.n);
}

static PyObject *WirePlan_get_k(WirePlanObject *self, void *c) { return PyLong_FromSsize_t(self->k); }
static PyObject *WirePlan_get_m(WirePlanObject *self, void *c) { return PyLong_FromSsize_t(self->m); }
static PyObject *WirePlan_get_version(WirePlanObject *self, void *c) { return PyLong_FromUnsignedLongLong(self->version); }

static PyGetSetDef WirePlan_getset[] = {
    {"posed_count", (getter)WirePlan_get_k, NULL, "number of posed clouds", NULL},
    {"pair_count", (getter)WirePlan_get_m, NULL, "number of pairs", NULL},
    {"scene_version", (getter)WirePlan_get_version, NULL, "the scene version it answers for", NULL},
    {"robot", (getter)WirePlan_get_robot, NULL, "the robot of joint requests, or None", NULL},
    {NULL},
};

static PyMethodDef WirePlan_methods[] = {
    {"reply", (PyCFunction)(void (*)(void))WirePlan_reply, METH_FASTCALL, WirePlan_reply_doc},
    {"set_robot", (PyCFunction)WirePlan_set_robot, METH_VARARGS, WirePlan_set_robot_doc},
    {"set_tree_robot", (PyCFunction)WirePlan_set_tree_robot, METH_VARARGS, WirePlan_set_tree_robot_doc},
    {"set_obstacle_speeds", (PyCFunction)WirePlan_set_obstacle_speeds, METH_O, WirePlan_set_obstacle_speeds_doc},
    {NULL, NULL, 0, NULL},
};

PyTypeObject WirePlanType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "clearance.server.native._native.WirePlan",
    .tp_basicsize = sizeof(WirePlanObject),
    .tp_dealloc = (destructor)WirePlan_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "WirePlan(posed, unused, trees_a, trees_b, idx_a, idx_b, cutoff, hints, margins, names_a, names_b,\n"
              "         scene_version, method, tol, max_t)\n\n"
              "One scene version's default distance query, answered from and to msgpack bytes\n"
              "in one call (see reply). idx_a / idx_b: pose slots in [0, len(posed)], the last\n"
              "being the identity (world-frame clouds); unused: the other moving clouds, whose\n"
              "poses a request may carry (read and ignored, as the Python path does).",
    .tp_methods = WirePlan_methods,
    .tp_getset = WirePlan_getset,
    .tp_init = (initproc)WirePlan_init,
    .tp_new = PyType_GenericNew,
};
