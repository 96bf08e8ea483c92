/* One pass over a packed point cloud: every point's fields into float32 columns.
 *
 * The compiled half of `readers.cloud.points_from_structured` (which keeps the numpy path for
 * a machine without a C compiler, and as the reference the tests hold this to). numpy needs one
 * strided copy per column, each reading the payload again and each a call that takes the GIL
 * back; here each point is read once and the GIL is released for the whole cloud. Same results
 * bit for bit: the same casts, the same float32 or float64 arithmetic for the time columns, and
 * the same invalid-return rule (0 < |x| + |y| + |z| < inf, in float32, on the converted values).
 *
 * decode(view, out, valid, spec, sec, nsec, stamp_ns) -> number of invalid returns
 *   view   the (H, W) or (N,) structured numpy view of the points (read through its strides)
 *   out    writable float32 buffer of C * N values: column c of point i at out[c * N + i]
 *   valid  writable buffer of N bytes: 1 where the point is kept, 0 where it is dropped
 *   spec   int32 buffer of 4 values per output column: byte offset in the point, type, time
 *          kind, byte swap; type -1 leaves the column to the caller. Columns 0-2 are x, y, z.
 *   sec, nsec, stamp_ns   the cloud's stamp (for absolute per-point times), as floats: the
 *          numpy path computes with float(sec) etc., and a hostile stamp beyond int64 ns must
 *          not fail here
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

enum { T_I8, T_U8, T_I16, T_U16, T_I32, T_U32, T_F32, T_F64 };
enum { K_PLAIN, K_REL_S, K_ABS_NS, K_ABS_S };

typedef struct {
    int32_t offset, type, kind, swap;
} column;

static inline uint16_t ld16(const uint8_t *p, int swap) {
    uint16_t v;
    memcpy(&v, p, 2);
    return swap ? __builtin_bswap16(v) : v;
}

static inline uint32_t ld32(const uint8_t *p, int swap) {
    uint32_t v;
    memcpy(&v, p, 4);
    return swap ? __builtin_bswap32(v) : v;
}

static inline uint64_t ld64(const uint8_t *p, int swap) {
    uint64_t v;
    memcpy(&v, p, 8);
    return swap ? __builtin_bswap64(v) : v;
}

typedef struct {
    float scale_f, sec_f, nsec_f, stamp_f;
    double sec_d, nsec_d, stamp_d;
} stamp;

#define MAX_COLUMNS 256  /* readers.cloud._MAX_KERNEL_COLUMNS */
#define ABI 1  /* readers.cloud._KERNEL_ABI: the argument and spec format of decode() */
#define BLOCK 512  /* points: 16 KB of 32-byte points, well inside L1 */

/* One column of `m` points into `dst`, one loop per type (and time kind). */
#define LOOP(expr)                                                    \
    for (Py_ssize_t i = 0; i < m; i++) {                              \
        const uint8_t *p = src + i * stride;                          \
        dst[i] = (expr);                                              \
    }

static inline float f32_at(const uint8_t *p, int swap) {
    uint32_t u = ld32(p, swap);
    float v;
    memcpy(&v, &u, 4);
    return v;
}

static inline double f64_at(const uint8_t *p, int swap) {
    uint64_t u = ld64(p, swap);
    double v;
    memcpy(&v, &u, 8);
    return v;
}

static void column_block(const uint8_t *src0, Py_ssize_t stride, Py_ssize_t m, const column *c,
                         const stamp *s, float *restrict dst) {
    const uint8_t *src = src0 + c->offset;
    const int sw = c->swap;
    const float scale_f = s->scale_f, sec_f = s->sec_f, nsec_f = s->nsec_f, stamp_f = s->stamp_f;
    const double sec_d = s->sec_d, nsec_d = s->nsec_d, stamp_d = s->stamp_d;
    switch (c->type) {
    case T_I8: LOOP((float)(int8_t)p[0]) break;
    case T_U8: LOOP((float)p[0]) break;
    case T_I16: LOOP((float)(int16_t)ld16(p, sw)) break;
    case T_U16: LOOP((float)ld16(p, sw)) break;
    case T_I32: LOOP((float)(int32_t)ld32(p, sw)) break;
    case T_U32: LOOP((float)ld32(p, sw)) break;
    case T_F32:  /* numpy keeps float32 fields in float32 arithmetic */
        switch (c->kind) {
        case K_REL_S: LOOP(f32_at(p, sw) * scale_f) break;
        case K_ABS_NS: LOOP(f32_at(p, sw) - stamp_f) break;
        case K_ABS_S: LOOP((f32_at(p, sw) - sec_f) * scale_f - nsec_f) break;
        default:
            if (sw) {
                LOOP(f32_at(p, 1))
            } else {
                LOOP(f32_at(p, 0))
            }
        }
        break;
    default:  /* T_F64 */
        switch (c->kind) {
        case K_REL_S: LOOP((float)f64_at(p, sw) * scale_f) break;  /* cast, then scale */
        case K_ABS_NS: LOOP((float)(f64_at(p, sw) - stamp_d)) break;
        case K_ABS_S: LOOP((float)((f64_at(p, sw) - sec_d) * 1e9 - nsec_d)) break;
        default: LOOP((float)f64_at(p, sw)) break;
        }
    }
}

/* The invalid-return rule over a block: s = |x|; s += |y|; s += |z| in float32 (as numpy adds
   them); kept when 0 < s < inf (NaN fails both). Returns the rows dropped. */
static Py_ssize_t check_block(const float *x, const float *y, const float *z, Py_ssize_t m,
                              uint8_t *keep) {
    Py_ssize_t bad = 0;
    for (Py_ssize_t i = 0; i < m; i++) {
        float a = fabsf(x[i]);
        a += fabsf(y[i]);
        a += fabsf(z[i]);
        uint8_t ok = a > 0.0f && a < INFINITY;
        keep[i] = ok;
        bad += !ok;
    }
    return bad;
}

/* x, y, z of native float32 for a block, each point read once, with the invalid-return rule
   of `check_block`. */
static Py_ssize_t xyz_block(const uint8_t *src, Py_ssize_t stride, Py_ssize_t m,
                            const column *cols, float *restrict x, float *restrict y,
                            float *restrict z, uint8_t *restrict keep) {
    const Py_ssize_t ox = cols[0].offset, oy = cols[1].offset, oz = cols[2].offset;
    Py_ssize_t bad = 0;
    for (Py_ssize_t i = 0; i < m; i++) {
        const uint8_t *p = src + i * stride;
        float a, b, c;
        memcpy(&a, p + ox, 4);
        memcpy(&b, p + oy, 4);
        memcpy(&c, p + oz, 4);
        x[i] = a;
        y[i] = b;
        z[i] = c;
        float t = fabsf(a);
        t += fabsf(b);
        t += fabsf(c);
        uint8_t ok = t > 0.0f && t < INFINITY;
        keep[i] = ok;
        bad += !ok;
    }
    return bad;
}

static PyObject *decode(PyObject *self, PyObject *args) {
    PyObject *view_obj;
    Py_buffer out, valid, spec;
    double sec, nsec, stamp_ns;  /* as Python floats, what the numpy path computes with */
    if (!PyArg_ParseTuple(args, "Ow*w*y*ddd", &view_obj, &out, &valid, &spec, &sec, &nsec,
                          &stamp_ns))
        return NULL;
    Py_buffer view;
    PyObject *result = NULL;
    if (PyObject_GetBuffer(view_obj, &view, PyBUF_STRIDED_RO) < 0) {
        PyBuffer_Release(&out);
        PyBuffer_Release(&valid);
        PyBuffer_Release(&spec);
        return NULL;
    }
    Py_ssize_t rows = 1, per_row = 1, row_stride = 0, point_stride = view.itemsize;
    if (view.ndim == 1) {
        per_row = view.shape[0];
        point_stride = view.strides[0];
    } else if (view.ndim == 2) {
        rows = view.shape[0];
        per_row = view.shape[1];
        row_stride = view.strides[0];
        point_stride = view.strides[1];
    } else {
        PyErr_SetString(PyExc_ValueError, "expected a 1-D or 2-D view of the points");
        goto done;
    }
    Py_ssize_t n = rows * per_row;
    Py_ssize_t n_cols = spec.len / (Py_ssize_t)sizeof(column);
    column cols[MAX_COLUMNS];
    if (n_cols > MAX_COLUMNS) {
        PyErr_SetString(PyExc_ValueError, "more columns than the kernel takes");
        goto done;
    }
    if (spec.len % (Py_ssize_t)sizeof(column) || n_cols < 3 || n < 0 ||
        out.len / (Py_ssize_t)sizeof(float) / n_cols < n || valid.len < n) {
        PyErr_SetString(PyExc_ValueError, "output, mask or column spec of the wrong size");
        goto done;
    }
    memcpy(cols, spec.buf, n_cols * sizeof(column));
    static const int32_t sizes[] = {1, 1, 2, 2, 4, 4, 4, 8};
    for (Py_ssize_t c = 0; c < n_cols; c++) {
        if (cols[c].type < -1 || cols[c].type > T_F64 || cols[c].kind < K_PLAIN ||
            cols[c].kind > K_ABS_S || (c < 3 && cols[c].type < 0) ||
            (cols[c].type >= 0 &&
             (cols[c].offset < 0 ||
              (Py_ssize_t)cols[c].offset + sizes[cols[c].type] > view.itemsize))) {
            PyErr_SetString(PyExc_ValueError, "a column outside the point, or of no known type");
            goto done;
        }
    }
    stamp s = {(float)1e9, (float)sec, (float)nsec, (float)stamp_ns, sec, nsec, stamp_ns};
    float *o = (float *)out.buf;
    uint8_t *keep = (uint8_t *)valid.buf;
    const uint8_t *base = (const uint8_t *)view.buf;
    Py_ssize_t dropped = 0;
    int xyz_f32 = 1;
    for (int c = 0; c < 3; c++)
        xyz_f32 &= cols[c].type == T_F32 && cols[c].kind == K_PLAIN && !cols[c].swap;
    Py_BEGIN_ALLOW_THREADS
    /* Blocks of points small enough that their bytes stay in L1 while every column is taken
       from them; within a block, one tight loop per column (the type is decided once). */
    for (Py_ssize_t r = 0; r < rows; r++) {
        const uint8_t *row = base + r * row_stride;
        for (Py_ssize_t w0 = 0; w0 < per_row; w0 += BLOCK) {
            Py_ssize_t m = per_row - w0 < BLOCK ? per_row - w0 : BLOCK;
            Py_ssize_t i0 = r * per_row + w0;
            const uint8_t *p0 = row + w0 * point_stride;
            Py_ssize_t c = 0;
            if (xyz_f32) {  /* the common case: x, y, z native float32, point by point */
                dropped += xyz_block(p0, point_stride, m, cols, o + i0, o + n + i0,
                                     o + 2 * n + i0, keep + i0);
                c = 3;
            }
            for (; c < n_cols; c++) {
                if (cols[c].type >= 0)
                    column_block(p0, point_stride, m, &cols[c], &s, o + c * n + i0);
            }
            if (!xyz_f32)
                dropped += check_block(o + i0, o + n + i0, o + 2 * n + i0, m, keep + i0);
        }
    }
    Py_END_ALLOW_THREADS
    result = PyLong_FromSsize_t(dropped);
done:
    PyBuffer_Release(&view);
    PyBuffer_Release(&out);
    PyBuffer_Release(&valid);
    PyBuffer_Release(&spec);
    return result;
}

static PyMethodDef methods[] = {
    {"decode", decode, METH_VARARGS,
     "decode(view, out, valid, spec, sec, nsec, stamp_ns) -> invalid returns (see the source)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_cdecode",
                                    "One-pass point cloud decode (see readers/_cdecode.c).", -1,
                                    methods};

PyMODINIT_FUNC PyInit__cdecode(void) {
    PyObject *m = PyModule_Create(&module);
    if (m != NULL && PyModule_AddIntConstant(m, "ABI", ABI) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
