/*
 * crop_mask, depth_world: a sensor frame's points in the world and cropped, one C unit of clearance.server.native._native.
 *
 * The region (server/scan/cloudproc.py Crop) is a z band, an optional axis-aligned box and an optional working area:
 * the annulus sector r_min <= |(x, y)| <= r_max within half_angle of the +x axis about the world z axis (tested as
 * x >= cos(half_angle) |(x, y)|, which is |atan2(y, x)| <= half_angle without the arc tangent). A NaN coordinate is
 * outside. crop_mask tests world points; depth_world makes each pixel of a depth image with a return a point of the
 * camera's optical frame (pinhole: ((u - cx) z / fx, (v - cy) z / fy, z)), places it in the world by T_world_camera
 * and keeps it when it is in the region: one pass over the pixels, nothing in between stored.
 */
#include "framecrop.h"

typedef struct {
    double z_min, z_max, lo[3], hi[3], r_min2, r_max2, cos_half;
    int area, angle;
} Region;

static void region_of(const double *t, Region *R) {
    R->z_min = t[0], R->z_max = t[1];
    for (int e = 0; e < 3; e++) R->lo[e] = t[2 + e], R->hi[e] = t[5 + e];
    R->r_min2 = t[8] > 0.0 ? t[8] * t[8] : 0.0;
    R->r_max2 = t[9] * t[9];
    R->angle = t[10] < M_PI;
    R->cos_half = cos(t[10]);
    R->area = t[8] > 0.0 || t[9] < INFINITY || R->angle;
}

static inline int in_region(const Region *R, double x, double y, double z) {
    if (!(z >= R->z_min && z <= R->z_max && z >= R->lo[2] && z <= R->hi[2])) return 0;
    if (!(x >= R->lo[0] && x <= R->hi[0] && y >= R->lo[1] && y <= R->hi[1])) return 0;
    if (!R->area) return 1;
    double r2 = x * x + y * y;
    if (!(r2 >= R->r_min2 && r2 <= R->r_max2)) return 0;
    return !R->angle || x >= R->cos_half * sqrt(r2);
}

static int buffer_of(PyObject *o, Py_buffer *v, int *have, const char *fn, const char *name, char fmt, Py_ssize_t len,
                     int writable) {
    if (PyObject_GetBuffer(o, v, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0)) < 0) return -1;
    *have = 1;
    int ok = fmt == 'd' ? format_is(v->format, 'd', 0) && v->itemsize == 8 : v->itemsize == 1;
    if (!ok || (len >= 0 && v->len != len)) {
        char desc[256];
        describe_buffer(v, desc, sizeof desc);
        PyErr_Format(PyExc_ValueError, "%s: %s: expected %zd bytes of C-contiguous %s, got %s", fn, name, len,
                     fmt == 'd' ? "float64" : "uint8", desc);
        return -1;
    }
    return 0;
}

const char crop_mask_doc[] =
    "crop_mask(points, region, out) -> inside\n\n"
    "out[i] = 1 when points[i] is in the region, else 0. points : (n, 3) float64, world frame; region : (11,) float64\n"
    "(z_min, z_max, box lo, box hi, r_min, r_max, half_angle: cloudproc.Crop.region); out : (n,) uint8, written.\n"
    "Returns the count inside. The GIL is released while it runs.";

PyObject *crop_mask(PyObject *mod, PyObject *args) {
    PyObject *o[3];
    if (!PyArg_ParseTuple(args, "OOO:crop_mask", &o[0], &o[1], &o[2])) return NULL;
    Py_buffer v[3];
    int have[3] = {0};
    PyObject *result = NULL;
    if (buffer_of(o[0], &v[0], &have[0], "crop_mask", "points", 'd', -1, 0) < 0) goto done;
    Py_ssize_t n = v[0].len / 24;
    if (v[0].len % 24 || buffer_of(o[1], &v[1], &have[1], "crop_mask", "region", 'd', 8 * REGION_LEN, 0) < 0 ||
        buffer_of(o[2], &v[2], &have[2], "crop_mask", "out", 'B', n, 1) < 0) {
        if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "crop_mask: points: expected (n, 3) float64");
        goto done;
    }
    Region R;
    region_of(v[1].buf, &R);
    const double *p = v[0].buf;
    unsigned char *out = v[2].buf;
    Py_ssize_t inside = 0;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < n; i++, p += 3) inside += out[i] = (unsigned char)in_region(&R, p[0], p[1], p[2]);
    Py_END_ALLOW_THREADS
    result = PyLong_FromSsize_t(inside);
done:
    for (int k = 0; k < 3; k++)
        if (have[k]) PyBuffer_Release(&v[k]);
    return result;
}

/* The depth in metres of pixel bytes b: 16-bit millimetres or float32 metres, either byte order; 0 for no return. */
static inline double depth_at(const unsigned char *b, int f32, int swap, float mm) {
    if (!f32) {
        uint16_t u = swap ? (uint16_t)(b[0] << 8 | b[1]) : (uint16_t)(b[0] | b[1] << 8);
        return (double)((float)u * mm); /* as numpy's float32 product: the same points bit for bit */
    }
    uint32_t w;
    memcpy(&w, b, 4);
    if (swap) w = __builtin_bswap32(w);
    float z;
    memcpy(&z, &w, 4);
    return isfinite(z) && z > 0.0f ? (double)z : 0.0;
}

typedef struct {
    const unsigned char *data;
    Py_ssize_t width, height, step;
    int f32, swap;
    float mm;
    const double *ru, *rv, *T; /* ray slopes per column and row; T_world_camera, row-major (12 of its 16) */
    Region R;
    double *out;
    Py_ssize_t n_out, no_return, outside;
    double extent;
} DepthJob;

/* A row's depths in metres (0: no return) into z. */
static void row_depths(const DepthJob *J, const unsigned char *restrict row, double *restrict z) {
    if (!J->f32 && !J->swap) { /* 16UC1 little-endian, the usual case: a loop the compiler vectorises */
        const float mm_m = J->mm;
        for (Py_ssize_t u = 0; u < J->width; u++) {
            uint16_t mm;
            memcpy(&mm, row + 2 * u, 2);
            z[u] = (double)((float)mm * mm_m);
        }
        return;
    }
    for (Py_ssize_t u = 0; u < J->width; u++) z[u] = depth_at(row + u * (J->f32 ? 4 : 2), J->f32, J->swap, J->mm);
}

/* Row by row: the depths, the world points of the whole row (vectorised arithmetic), then the ones with a return
 * and in the region written out in order. */
static void depth_run(DepthJob *J, double *buf) {
    const double T0 = J->T[0], T1 = J->T[1], T2 = J->T[2], T3 = J->T[3], T4 = J->T[4], T5 = J->T[5], T6 = J->T[6],
                 T7 = J->T[7], T8 = J->T[8], T9 = J->T[9], T10 = J->T[10], T11 = J->T[11];
    const Py_ssize_t w = J->width;
    double *restrict z = buf, *restrict wx = buf + w, *restrict wy = buf + 2 * w, *restrict wz = buf + 3 * w;
    const double *restrict ru = J->ru;
    double *o = J->out, extent = 0.0;
    Py_ssize_t no_return = 0, outside = 0;
    for (Py_ssize_t v = 0; v < J->height; v++) {
        row_depths(J, J->data + v * J->step, z);
        const double ry = J->rv[v];
        for (Py_ssize_t u = 0; u < w; u++) {
            double x = ru[u] * z[u], y = ry * z[u];
            wx[u] = T0 * x + T1 * y + T2 * z[u] + T3;
            wy[u] = T4 * x + T5 * y + T6 * z[u] + T7;
            wz[u] = T8 * x + T9 * y + T10 * z[u] + T11;
        }
        for (Py_ssize_t u = 0; u < w; u++) {
            if (!(z[u] > 0.0)) {
                no_return++;
            } else if (!in_region(&J->R, wx[u], wy[u], wz[u])) {
                outside++;
            } else {
                o[0] = wx[u], o[1] = wy[u], o[2] = wz[u];
                o += 3;
                double a = fabs(wx[u]), b = fabs(wy[u]), c = fabs(wz[u]);
                a = a > b ? a : b;
                a = a > c ? a : c;
                extent = a > extent ? a : extent;
            }
        }
    }
    J->n_out = (o - J->out) / 3;
    J->no_return = no_return, J->outside = outside;
    J->extent = extent;
}

const char depth_world_doc[] =
    "depth_world(data, width, height, step, kind, big_endian, ru, rv, T_world_camera, region, out)\n"
    "    -> (n, no_return, outside, extent_m)\n\n"
    "The points of a depth image's pixels with a return, in the world frame, those in the region, row-major pixel\n"
    "order, into out[:n]. data : the image's bytes (height rows of step bytes); kind 0: 16-bit millimetres (16UC1),\n"
    "1: float32 metres (32FC1; NaN, inf and <= 0: no return); 0 mm is no return. ru : (width,) float64 (u - cx) / fx;\n"
    "rv : (height,) float64 (v - cy) / fy. T_world_camera : (4, 4) float64. region : (11,) float64 as crop_mask's.\n"
    "out : (width * height, 3) float64, written. extent_m : the largest |coordinate| written. The GIL is released.";

PyObject *depth_world(PyObject *mod, PyObject *args) {
    PyObject *o[6];
    DepthJob J = {0};
    int kind, big;
    if (!PyArg_ParseTuple(args, "OnnnipOOOOO:depth_world", &o[0], &J.width, &J.height, &J.step, &kind, &big, &o[1],
                          &o[2], &o[3], &o[4], &o[5]))
        return NULL;
    if (J.width < 1 || J.height < 1 || (kind != 0 && kind != 1) || J.step < J.width * (kind ? 4 : 2)) {
        PyErr_Format(PyExc_ValueError, "depth_world: expected width, height >= 1, kind 0 or 1 and step >= width x "
                     "bytes per pixel, got %zd x %zd, kind %d, step %zd", J.width, J.height, kind, J.step);
        return NULL;
    }
    Py_buffer v[6];
    int have[6] = {0};
    PyObject *result = NULL;
    const Py_ssize_t n = J.width * J.height;
    const char *names[6] = {"data", "ru", "rv", "T_world_camera", "region", "out"};
    const char fmts[6] = {'B', 'd', 'd', 'd', 'd', 'd'};
    const Py_ssize_t lens[6] = {J.step * J.height, 8 * J.width, 8 * J.height, 8 * 16, 8 * REGION_LEN, 24 * n};
    for (int k = 0; k < 6; k++)
        if (buffer_of(o[k], &v[k], &have[k], "depth_world", names[k], fmts[k], lens[k], k == 5) < 0) goto done;
    J.data = v[0].buf, J.ru = v[1].buf, J.rv = v[2].buf, J.T = v[3].buf, J.out = v[5].buf;
    J.f32 = kind, J.mm = 0.001f;
    J.swap = big ? 1 : 0; /* the extension is built for little-endian hosts (format_is's convention) */
    region_of(v[4].buf, &J.R);
    double *buf = PyMem_RawMalloc(4 * (size_t)J.width * sizeof(double));
    if (!buf) {
        PyErr_NoMemory();
        goto done;
    }
    Py_BEGIN_ALLOW_THREADS
    depth_run(&J, buf);
    Py_END_ALLOW_THREADS
    PyMem_RawFree(buf);
    result = Py_BuildValue("(nnnd)", J.n_out, J.no_return, J.outside, J.extent);
done:
    for (int k = 0; k < 6; k++)
        if (have[k]) PyBuffer_Release(&v[k]);
    return result;
}
