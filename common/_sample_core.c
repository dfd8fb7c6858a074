/* The compiled per-sample core: the hottest per-sample arithmetic and the published bytes.
 *
 * Each function is the twin of a Python reference (named in its comment) that stays the
 * behaviour: ftbridge.sample_core chooses between the two, and the tests run both on the
 * same inputs and require equal results. The arithmetic is the reference's, operation for
 * operation in the same order, on IEEE doubles (built with -ffp-contract=off: no fused
 * multiply-add), so the results are bit for bit the reference's (on Python 3.11, whose
 * sum() adds in order as this code does). Whatever the fast case does not cover (a long
 * filter step, an input of another shape, a non-finite filter input or wrench, an
 * out-of-range integer) returns None, and the caller runs the reference, which raises or
 * handles it as it always did: this code never decides a fault on its own. Where the
 * reference lets a NaN through (the compensation, the pose, the bounds, which the
 * pipeline checks after), so does its twin.
 *
 * Plain CPython C API, no numpy headers: output arrays come from numpy.empty and are
 * filled through the buffer protocol.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <errno.h>
#include <math.h>
#include <stdint.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>

#include "_ft_step.h"
#include "_pose_sync.h"
#include "_stream_clock.h"

static PyObject *numpy_empty;  /* numpy.empty */
static PyObject *shape_six;    /* (6,) */

/* ---- reading numbers ----------------------------------------------------------------- */

static int is_float64_format(const char *format)
{
    /* native doubles; "<d" (little-endian) is native only on a little-endian host */
    return format != NULL && (strcmp(format, "d") == 0 || strcmp(format, "=d") == 0 ||
                              (PY_LITTLE_ENDIAN && strcmp(format, "<d") == 0));
}

/* Read a float64 array of shape (rows,) (cols == 0) or (rows, cols) from a buffer, any
 * strides. 0 on success, -1 (error cleared) when obj is not such a buffer. */
static int read_buffer(PyObject *obj, double *out, Py_ssize_t rows, Py_ssize_t cols)
{
    Py_buffer view;
    if (!PyObject_CheckBuffer(obj)) {
        return -1;
    }
    if (PyObject_GetBuffer(obj, &view, PyBUF_STRIDES | PyBUF_FORMAT) != 0) {
        PyErr_Clear();
        return -1;
    }
    int ok = is_float64_format(view.format) && view.itemsize == 8 &&
             view.ndim == (cols == 0 ? 1 : 2) && view.shape[0] == rows &&
             (cols == 0 || view.shape[1] == cols);
    if (ok) {
        const char *base = (const char *)view.buf;
        for (Py_ssize_t i = 0; i < rows; i++) {
            if (cols == 0) {
                memcpy(&out[i], base + i * view.strides[0], sizeof(double));
            } else {
                for (Py_ssize_t j = 0; j < cols; j++) {
                    memcpy(&out[i * cols + j], base + i * view.strides[0] + j * view.strides[1],
                           sizeof(double));
                }
            }
        }
    }
    PyBuffer_Release(&view);
    return ok ? 0 : -1;
}

/* n numbers from a list or tuple of Python floats or ints (exactly as float(x) converts
 * them); -1 (error cleared) otherwise. */
static int read_sequence(PyObject *obj, double *out, Py_ssize_t n)
{
    if (!(PyList_Check(obj) || PyTuple_Check(obj)) || PySequence_Fast_GET_SIZE(obj) != n) {
        return -1;
    }
    PyObject **items = PySequence_Fast_ITEMS(obj);
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *item = items[i];
        if (PyFloat_CheckExact(item)) {
            out[i] = PyFloat_AS_DOUBLE(item);
        } else if (PyLong_CheckExact(item)) {
            out[i] = PyLong_AsDouble(item);
            if (out[i] == -1.0 && PyErr_Occurred()) {
                PyErr_Clear();
                return -1;
            }
        } else {
            return -1;
        }
    }
    return 0;
}

static int read_vector(PyObject *obj, double *out, Py_ssize_t n)
{
    if (read_buffer(obj, out, n, 0) == 0) {
        return 0;
    }
    return read_sequence(obj, out, n);
}

/* A 3x3 matrix: a float64 buffer of shape (3, 3), or three rows of three numbers. */
static int read_matrix3(PyObject *obj, double *out)
{
    if (read_buffer(obj, out, 3, 3) == 0) {
        return 0;
    }
    if (!(PyList_Check(obj) || PyTuple_Check(obj)) || PySequence_Fast_GET_SIZE(obj) != 3) {
        return -1;
    }
    for (Py_ssize_t i = 0; i < 3; i++) {
        if (read_sequence(PySequence_Fast_GET_ITEM(obj, i), out + 3 * i, 3) != 0) {
            return -1;
        }
    }
    return 0;
}

/* A fresh float64 ndarray of the given shape (a tuple) holding the count values. */
static PyObject *new_array(PyObject *shape, const double *values, size_t count)
{
    PyObject *array = PyObject_CallOneArg(numpy_empty, shape);
    if (array == NULL) {
        return NULL;
    }
    Py_buffer view;
    if (PyObject_GetBuffer(array, &view, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS) != 0) {
        Py_DECREF(array);
        return NULL;
    }
    memcpy(view.buf, values, count * sizeof(double));
    PyBuffer_Release(&view);
    return array;
}

/* A fresh float64 ndarray of shape (6,) holding values. */
static PyObject *new_array6(const double *values)
{
    return new_array(shape_six, values, 6);
}

/* ---- RDT record ---------------------------------------------------------------------- */

static uint32_t be32(const unsigned char *p)
{
    return ((uint32_t)p[0] << 24) | ((uint32_t)p[1] << 16) | ((uint32_t)p[2] << 8) | p[3];
}

/* rdt_record(raw, si_per_count) -> (rdt_sequence, ft_sequence, status, counts, wrench)
 *
 * Reference: NetFtDriver._decode's real-time branch -- RDT_RECORD (">IIIiiiiii") unpacked,
 * wrench = float64(counts) * si_per_count. None unless raw is one 36-byte record and
 * si_per_count six float64. */
static PyObject *rdt_record(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "rdt_record(raw, si_per_count)");
        return NULL;
    }
    Py_buffer raw;
    if (PyObject_GetBuffer(args[0], &raw, PyBUF_SIMPLE) != 0) {
        PyErr_Clear();
        Py_RETURN_NONE;
    }
    double scale[6];
    if (raw.len != 36 || read_vector(args[1], scale, 6) != 0) {
        PyBuffer_Release(&raw);
        Py_RETURN_NONE;
    }
    const unsigned char *p = (const unsigned char *)raw.buf;
    uint32_t header[3];
    int32_t counts[6];
    for (int i = 0; i < 3; i++) {
        header[i] = be32(p + 4 * i);
    }
    for (int i = 0; i < 6; i++) {
        counts[i] = (int32_t)be32(p + 12 + 4 * i);
    }
    PyBuffer_Release(&raw);
    double wrench[6];
    for (int i = 0; i < 6; i++) {
        wrench[i] = (double)counts[i] * scale[i];  /* F = counts_F / cpf * u_F (per count) */
    }
    PyObject *count_tuple = PyTuple_New(6);
    if (count_tuple == NULL) {
        return NULL;
    }
    for (int i = 0; i < 6; i++) {
        PyObject *value = PyLong_FromLong(counts[i]);
        if (value == NULL) {
            Py_DECREF(count_tuple);
            return NULL;
        }
        PyTuple_SET_ITEM(count_tuple, i, value);
    }
    PyObject *array = new_array6(wrench);
    if (array == NULL) {
        Py_DECREF(count_tuple);
        return NULL;
    }
    return Py_BuildValue("(kkkNN)", (unsigned long)header[0], (unsigned long)header[1],
                         (unsigned long)header[2], count_tuple, array);
}

/* ---- the steady-state Kalman step ---------------------------------------------------- */

static int read_list6(PyObject *list, double *out)
{
    if (!PyList_CheckExact(list) || PyList_GET_SIZE(list) != 6) {
        return -1;
    }
    return read_sequence(list, out, 6);
}

static int write_list6(PyObject *list, const double *values)
{
    for (Py_ssize_t i = 0; i < 6; i++) {
        PyObject *value = PyFloat_FromDouble(values[i]);
        if (value == NULL) {
            return -1;
        }
        PyList_SetItem(list, i, value);  /* steals value, drops the old item */
    }
    return 0;
}

/* kalman_steady_step(x0, x1, K0, K1, dt, period_ns, tolerance, z, t_ns, last_t_ns)
 *   -> ndarray (6,) or None
 *
 * Reference: WrenchKalmanFilter.step on an initialised steady-state filter -- the
 * finiteness check, _advance's one-period test and _advance_steady:
 *     x0- = x0 + dt x1,  y = z - x0-,  x0 = x0- + K0 y,  x1 = x1 + K1 y
 * x0 and x1 (lists of six floats) are updated in place. None (nothing changed) when the
 * step is not one period (lost samples: the reference's _advance_long), z is not six
 * finite numbers, or a time is not an int64: the reference then runs. */
static PyObject *kalman_steady_step(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 10) {
        PyErr_SetString(PyExc_TypeError,
                        "kalman_steady_step(x0, x1, K0, K1, dt, period_ns, tolerance, z, t_ns, "
                        "last_t_ns)");
        return NULL;
    }
    PyObject *x0s = args[0], *x1s = args[1], *t_obj = args[8], *last_obj = args[9];
    /* each conversion checked at once: no C-API call runs with an exception set */
    double dt = PyFloat_AsDouble(args[4]);
    if (dt == -1.0 && PyErr_Occurred()) {
        PyErr_Clear();
        Py_RETURN_NONE;
    }
    double period_ns = PyFloat_AsDouble(args[5]);
    if (period_ns == -1.0 && PyErr_Occurred()) {
        PyErr_Clear();
        Py_RETURN_NONE;
    }
    double tolerance = PyFloat_AsDouble(args[6]);
    if (tolerance == -1.0 && PyErr_Occurred()) {
        PyErr_Clear();
        Py_RETURN_NONE;
    }
    if (t_obj != Py_None && last_obj != Py_None) {
        int overflow_t = 0, overflow_last = 0;
        long long t = PyLong_AsLongLongAndOverflow(t_obj, &overflow_t);
        long long last = PyLong_AsLongLongAndOverflow(last_obj, &overflow_last);
        long long step;
        if (PyErr_Occurred()) {
            PyErr_Clear();
            Py_RETURN_NONE;
        }
        if (overflow_t || overflow_last || __builtin_sub_overflow(t, last, &step)) {
            Py_RETURN_NONE;
        }
        /* periods = (t_ns - last) / period_ns: the int converted to the nearest double */
        double periods = (double)step / period_ns;
        if (periods > 0.0 && fabs(periods - 1.0) > tolerance) {
            Py_RETURN_NONE;
        }
    }
    double z[6], x0[6], x1[6], K0[6], K1[6];
    if (read_vector(args[7], z, 6) != 0 || read_list6(x0s, x0) != 0 ||
        read_list6(x1s, x1) != 0 || read_list6(args[2], K0) != 0 ||
        read_list6(args[3], K1) != 0) {
        Py_RETURN_NONE;
    }
    /* the reference's check: math.isfinite(sum(z)) (a sum that overflows fails it too) */
    double total = 0.0;
    for (int j = 0; j < 6; j++) {
        total += z[j];
    }
    if (!isfinite(total)) {
        Py_RETURN_NONE;
    }
    for (int j = 0; j < 6; j++) {
        double x1j = x1[j];
        double prior = x0[j] + dt * x1j;  /* x- = F x */
        double y = z[j] - prior;          /* x+ = x- + K (z - x-_0) */
        x0[j] = prior + K0[j] * y;
        x1[j] = x1j + K1[j] * y;
    }
    if (write_list6(x0s, x0) != 0 || write_list6(x1s, x1) != 0) {
        return NULL;
    }
    return new_array6(x0);
}

/* ---- gravity compensation ------------------------------------------------------------ */

/* gravity_compensate(constants, wrench, R_P_S) -> ndarray (6,) or None
 *
 * Reference: GravityCompensator.compensate. constants = (gx, gy, gz, cx, cy, cz, F0x, F0y,
 * F0z, M0x, M0y, M0z):
 *     F_G = R_P_S^T g_P,  F_ext = F_m - F0 - F_G,  M_ext = M_m - M0 - x_cog x F_G
 * None when an input is not of the expected shape (the reference raises). */
static PyObject *gravity_compensate(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "gravity_compensate(constants, wrench, R_P_S)");
        return NULL;
    }
    double c[12], w[6], R[9];
    if (read_sequence(args[0], c, 12) != 0 || read_vector(args[1], w, 6) != 0 ||
        read_matrix3(args[2], R) != 0) {
        Py_RETURN_NONE;
    }
    double gx = c[0], gy = c[1], gz = c[2], cx = c[3], cy = c[4], cz = c[5];
    double Gx = R[0] * gx + R[3] * gy + R[6] * gz;
    double Gy = R[1] * gx + R[4] * gy + R[7] * gz;
    double Gz = R[2] * gx + R[5] * gy + R[8] * gz;
    double out[6] = {
        w[0] - c[6] - Gx,
        w[1] - c[7] - Gy,
        w[2] - c[8] - Gz,
        w[3] - c[9] - (cy * Gz - cz * Gy),
        w[4] - c[10] - (cz * Gx - cx * Gz),
        w[5] - c[11] - (cx * Gy - cy * Gx),
    };
    return new_array6(out);
}

/* ---- WrenchSample's protobuf bytes --------------------------------------------------- */

typedef struct {
    unsigned char *data;
    Py_ssize_t size;
    Py_ssize_t capacity;
} Writer;

static int reserve(Writer *w, Py_ssize_t more)
{
    if (w->size + more <= w->capacity) {
        return 0;
    }
    Py_ssize_t capacity = 2 * (w->size + more);
    unsigned char *data = PyMem_Realloc(w->data, (size_t)capacity);
    if (data == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    w->data = data;
    w->capacity = capacity;
    return 0;
}

static void put_varint_unchecked(Writer *w, uint64_t value)
{
    while (value >= 0x80) {
        w->data[w->size++] = (unsigned char)(value | 0x80);
        value >>= 7;
    }
    w->data[w->size++] = (unsigned char)value;
}

static int put_varint(Writer *w, uint64_t value)
{
    if (reserve(w, 10) != 0) {
        return -1;
    }
    put_varint_unchecked(w, value);
    return 0;
}

static int put_bytes(Writer *w, uint64_t tag, const char *bytes, Py_ssize_t size)
{
    if (reserve(w, 20 + size) != 0) {
        return -1;
    }
    put_varint_unchecked(w, tag);
    put_varint_unchecked(w, (uint64_t)size);
    memcpy(w->data + w->size, bytes, (size_t)size);
    w->size += size;
    return 0;
}

static int put_packed_doubles(Writer *w, uint64_t tag, const double *values, Py_ssize_t n)
{
    if (n == 0) {
        return 0;  /* proto3: an empty repeated field is not written */
    }
    if (reserve(w, 20 + 8 * n) != 0) {
        return -1;
    }
    put_varint_unchecked(w, tag);
    put_varint_unchecked(w, (uint64_t)(8 * n));
    for (Py_ssize_t i = 0; i < n; i++) {
        uint64_t bits;
        memcpy(&bits, &values[i], 8);
        for (int b = 0; b < 8; b++) {  /* little-endian on the wire */
            w->data[w->size++] = (unsigned char)(bits >> (8 * b));
        }
    }
    return 0;
}

/* An optional 0..3 sigma vector: a tuple or list of numbers. -1 when not that. */
static int read_sigma(PyObject *obj, double *out, Py_ssize_t *n)
{
    if (!(PyList_Check(obj) || PyTuple_Check(obj))) {
        return -1;
    }
    *n = PySequence_Fast_GET_SIZE(obj);
    if (*n > 3) {
        return -1;
    }
    return read_sequence(obj, out, *n);
}

enum { TAG_VARINT = 0, TAG_I64 = 1, TAG_LEN = 2 };
#define TAG(field, kind) ((uint64_t)(((field) << 3) | (kind)))

/* encode_wrench_sample(seq, t_ns, utc_ns, frame, wrench, pose_source, flags, sensor_seq,
 *                      pose_age_ns, sigma_force, sigma_torque, tool) -> bytes or None
 *
 * Reference: WrenchSample(...).SerializeToString() as Pipeline._publish builds it
 * (proto/ftbridge.proto: fields in number order, zero scalars and empty strings and
 * repeated fields left out, repeated numbers packed, pose_age_ns written whenever given).
 * wrench is (fx, fy, fz, tx, ty, tz); flags any collection of Flag numbers (written in
 * ascending order, as sorted() gives them). None when the wrench is not finite (the
 * reference raises through require_finite) or an argument is outside what the message
 * holds: the caller then builds the message, which refuses it as it always did. The
 * bounds are written as given (the pipeline leaves a non-finite one out before). */
static PyObject *encode_wrench_sample(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 12) {
        PyErr_SetString(PyExc_TypeError,
                        "encode_wrench_sample(seq, t_ns, utc_ns, frame, wrench, pose_source, "
                        "flags, sensor_seq, pose_age_ns, sigma_force, sigma_torque, tool)");
        return NULL;
    }
    /* each conversion checked at once: no C-API call runs with an exception set */
#define CONVERTED_OR_NONE(expression, variable)                                            \
    variable = (expression);                                                               \
    if (PyErr_Occurred()) {                                                                \
        PyErr_Clear();                                                                     \
        Py_RETURN_NONE;                                                                    \
    }
    unsigned long long seq, sensor_seq;
    long long t_ns, utc_ns, age = 0;
    long pose_source;
    CONVERTED_OR_NONE(PyLong_AsUnsignedLongLong(args[0]), seq)
    CONVERTED_OR_NONE(PyLong_AsLongLong(args[1]), t_ns)
    CONVERTED_OR_NONE(PyLong_AsLongLong(args[2]), utc_ns)
    CONVERTED_OR_NONE(PyLong_AsLong(args[5]), pose_source)
    CONVERTED_OR_NONE(PyLong_AsUnsignedLongLong(args[7]), sensor_seq)
    int has_age = args[8] != Py_None;
    if (has_age) {
        CONVERTED_OR_NONE(PyLong_AsLongLong(args[8]), age)
    }
#undef CONVERTED_OR_NONE
    double wrench[6], sigma_f[3], sigma_t[3];
    Py_ssize_t n_sigma_f, n_sigma_t;
    if (read_vector(args[4], wrench, 6) != 0 || read_sigma(args[9], sigma_f, &n_sigma_f) != 0 ||
        read_sigma(args[10], sigma_t, &n_sigma_t) != 0 || pose_source < 0 ||
        pose_source > 127) {
        Py_RETURN_NONE;
    }
    double total = 0.0;  /* as _publish: one sum carries any NaN or infinity */
    for (int i = 0; i < 6; i++) {
        total += wrench[i];
    }
    if (!isfinite(total)) {
        Py_RETURN_NONE;
    }
    uint64_t flag_bits = 0;
    PyObject *iterator = PyObject_GetIter(args[6]);
    if (iterator == NULL) {
        PyErr_Clear();
        Py_RETURN_NONE;
    }
    PyObject *item;
    while ((item = PyIter_Next(iterator)) != NULL) {
        long flag = PyLong_AsLong(item);
        Py_DECREF(item);
        if (flag < 0 || flag > 63) {  /* also -1 on error */
            Py_DECREF(iterator);
            PyErr_Clear();
            Py_RETURN_NONE;
        }
        flag_bits |= (uint64_t)1 << flag;
    }
    Py_DECREF(iterator);
    if (PyErr_Occurred()) {
        PyErr_Clear();
        Py_RETURN_NONE;
    }
    Py_ssize_t frame_size, tool_size;
    const char *frame = PyUnicode_Check(args[3]) ? PyUnicode_AsUTF8AndSize(args[3], &frame_size)
                                                 : NULL;
    const char *tool = PyUnicode_Check(args[11]) ? PyUnicode_AsUTF8AndSize(args[11], &tool_size)
                                                 : NULL;
    if (frame == NULL || tool == NULL) {
        PyErr_Clear();
        Py_RETURN_NONE;
    }

    Writer w = {NULL, 0, 0};
    int failed = reserve(&w, 256 + frame_size + tool_size);
    if (!failed && seq != 0) {
        failed = put_varint(&w, TAG(1, TAG_VARINT)) || put_varint(&w, seq);
    }
    if (!failed && t_ns != 0) {
        failed = put_varint(&w, TAG(2, TAG_VARINT)) || put_varint(&w, (uint64_t)t_ns);
    }
    if (!failed && utc_ns != 0) {
        failed = put_varint(&w, TAG(3, TAG_VARINT)) || put_varint(&w, (uint64_t)utc_ns);
    }
    if (!failed && frame_size > 0) {
        failed = put_bytes(&w, TAG(4, TAG_LEN), frame, frame_size);
    }
    if (!failed) {
        failed = put_packed_doubles(&w, TAG(5, TAG_LEN), wrench, 3) ||
                 put_packed_doubles(&w, TAG(6, TAG_LEN), wrench + 3, 3);
    }
    if (!failed && pose_source != 0) {
        failed = put_varint(&w, TAG(7, TAG_VARINT)) || put_varint(&w, (uint64_t)pose_source);
    }
    if (!failed && flag_bits != 0) {
        /* every flag number is below 64: one byte each */
        failed = put_varint(&w, TAG(8, TAG_LEN)) ||
                 put_varint(&w, (uint64_t)__builtin_popcountll(flag_bits));
        for (int flag = 0; !failed && flag < 64; flag++) {
            if (flag_bits >> flag & 1) {
                failed = put_varint(&w, (uint64_t)flag);
            }
        }
    }
    if (!failed && sensor_seq != 0) {
        failed = put_varint(&w, TAG(9, TAG_VARINT)) || put_varint(&w, sensor_seq);
    }
    if (!failed && has_age) {
        failed = put_varint(&w, TAG(10, TAG_VARINT)) || put_varint(&w, (uint64_t)age);
    }
    if (!failed) {
        failed = put_packed_doubles(&w, TAG(11, TAG_LEN), sigma_f, n_sigma_f) ||
                 put_packed_doubles(&w, TAG(12, TAG_LEN), sigma_t, n_sigma_t);
    }
    if (!failed && tool_size > 0) {
        failed = put_bytes(&w, TAG(23, TAG_LEN), tool, tool_size);
    }
    PyObject *result = failed ? NULL : PyBytes_FromStringAndSize((const char *)w.data, w.size);
    PyMem_Free(w.data);
    return result;
}

/* ---- one UDP datagram with the kernel's drop count and arrival stamp ----------------- */

#ifndef SO_RXQ_OVFL
#define SO_RXQ_OVFL 40
#endif
#ifndef SO_TIMESTAMPNS
#define SO_TIMESTAMPNS 35
#endif

static PyObject *str_current, *str_offset_ns, *str_steps;

static long long clock_ns(clockid_t clock)
{
    struct timespec now;
    clock_gettime(clock, &now);
    return (long long)now.tv_sec * 1000000000LL + now.tv_nsec;
}

/* udp_socket's per-process state of the datagram reads, held in C for a read: the
 * WallClockWatch's offset (offset_known, offset_ns) and the steps it saw, and the kernel's
 * drop count (drops, when drops_seen). */
typedef struct {
    int offset_known;
    long long offset_ns;
    long long steps;
    uint32_t drops;
    int drops_seen;
} WatchState;

/* One non-blocking recvmsg into io with room for the drop count and the stamp: its size, or
 * -1 with errno (EAGAIN: nothing waiting), or -2 when a signal handler raised (EINTR is
 * tried again after the handlers, as Python does: PEP 475). It never waits, so the GIL is
 * kept. */
static ssize_t receive_one(int fd, struct iovec *io, char *control, size_t control_size,
                           struct msghdr *message)
{
    for (;;) {
        memset(message, 0, sizeof(*message));
        message->msg_iov = io;
        message->msg_iovlen = 1;
        message->msg_control = control;
        message->msg_controllen = control_size;
        ssize_t size = recvmsg(fd, message, MSG_DONTWAIT);
        if (size >= 0 || errno != EINTR) {
            return size;
        }
        if (PyErr_CheckSignals() != 0) {
            return -2;
        }
    }
}

/* The ancillary data of one datagram (udp_socket.receive_into's reading of it) on the
 * watch's state held in C (state: the offset, the steps; the drop count, drops_seen set
 * when the datagram carried one), the clocks read as a pair (the monotonic clock before
 * and after the wall clock, at most pair_ns apart, three tries), and the kernel's stamp
 * moved onto the monotonic clock:
 *     arrival_mono = arrival_real - (now_real - now_mono)
 * refused (-1: the caller stamps it when read) after a step of the offset beyond step_ns,
 * or when later than the read or more than max_age_ns before it. */
static long long datagram_arrival(struct msghdr *message, long long pair_ns, long long step_ns,
                                  long long max_age_ns, WatchState *state)
{
    if (message->msg_controllen == 0) {
        return -1;
    }
    const struct timespec *stamp = NULL;
    int stamp_seen = 0;
    for (struct cmsghdr *c = CMSG_FIRSTHDR(message); c != NULL; c = CMSG_NXTHDR(message, c)) {
        size_t data = c->cmsg_len - CMSG_LEN(0);
        if (c->cmsg_level != SOL_SOCKET) {
            continue;
        }
        if (c->cmsg_type == SO_RXQ_OVFL && data >= sizeof(uint32_t)) {
            memcpy(&state->drops, CMSG_DATA(c), sizeof(state->drops));
            state->drops_seen = 1;
        } else if (c->cmsg_type == SO_TIMESTAMPNS && !stamp_seen) {
            stamp_seen = 1;
            stamp = data >= sizeof(struct timespec) ? (const struct timespec *)CMSG_DATA(c) : NULL;
        }
    }
    long long real = 0, mono = 0;
    int paired = 0;
    for (int attempt = 0; attempt < 3 && !paired; attempt++) {
        long long before = clock_ns(CLOCK_MONOTONIC);
        real = clock_ns(CLOCK_REALTIME);
        long long after = clock_ns(CLOCK_MONOTONIC);
        if (after - before <= pair_ns) {
            long long sum = before + after;
            mono = sum >= 0 ? sum / 2 : -((-sum + 1) / 2);
            paired = 1;
        }
    }
    if (!paired) {
        return -1;
    }
    long long offset = real - mono;
    int had = state->offset_known;
    long long previous = state->offset_ns;
    state->offset_known = 1;
    state->offset_ns = offset;
    if (had) {
        long long change = offset - previous;
        if (change > step_ns || -change > step_ns) {
            state->steps += 1;
            return -1;
        }
    }
    if (stamp == NULL) {
        return -1;
    }
    long long arrival = (long long)stamp->tv_sec * 1000000000LL + stamp->tv_nsec - offset;
    long long age = mono - arrival;
    return age < 0 || age > max_age_ns ? -1 : arrival;
}

/* owner.name = value, taking the reference to value (NULL: its making failed); nonzero when
 * it fails. After a write that failed (its exception pending) the next is not tried. */
static int set_taken(PyObject *owner, PyObject *name, PyObject *value)
{
    int failed = value == NULL || PyErr_Occurred() != NULL ||
                 PyObject_SetAttr(owner, name, value) != 0;
    Py_XDECREF(value);
    return failed;
}

/* The watch's offset into state (the rest zeroed); nonzero with an error. */
static int watch_read(PyObject *watch, WatchState *state)
{
    memset(state, 0, sizeof(*state));
    PyObject *last = PyObject_GetAttr(watch, str_offset_ns);
    if (last == NULL) {
        return -1;
    }
    state->offset_known = last != Py_None;
    state->offset_ns = state->offset_known ? PyLong_AsLongLong(last) : 0;
    Py_DECREF(last);
    return state->offset_ns == -1 && PyErr_Occurred() ? -1 : 0;
}

/* What the reads moved, back into watch (offset, steps added) and drops (the count);
 * nonzero with an error. With an error pending on entry nothing is written. */
static int watch_write(PyObject *watch, PyObject *drops, const WatchState *state)
{
    int failed = 0;
    if (state->offset_known) {
        failed |= set_taken(watch, str_offset_ns, PyLong_FromLongLong(state->offset_ns));
    }
    if (state->steps > 0) {
        PyObject *before = PyObject_GetAttr(watch, str_steps);
        PyObject *more = PyLong_FromLongLong(state->steps);
        PyObject *after = before == NULL || more == NULL ? NULL : PyNumber_Add(before, more);
        failed |= set_taken(watch, str_steps, after);
        Py_XDECREF(before);
        Py_XDECREF(more);
    }
    if (state->drops_seen) {
        failed |= set_taken(drops, str_current, PyLong_FromUnsignedLong(state->drops));
    }
    return failed;
}

/* receive_datagram(watch, pair_ns, step_ns, max_age_ns, fd, buffer, drops)
 *   -> (size, arrival_ns or None), or None when nothing is waiting
 *
 * Reference: udp_socket.receive_into (and read_clocks, KernelDrops.update,
 * WallClockWatch.arrival_ns, whose state it reads and writes: drops._current,
 * watch._offset_ns, watch.steps). One non-blocking recvmsg into buffer; when the datagram
 * has ancillary data, the drop count taken from it, the clocks read as a pair (the
 * monotonic clock before and after the wall clock, at most pair_ns apart, three tries),
 * and the kernel's stamp moved onto the monotonic clock:
 *     arrival_mono = arrival_real - (now_real - now_mono)
 * refused after a step of the offset beyond step_ns, or when later than the read or more
 * than max_age_ns before it. A receive error raises OSError as socket.recvmsg_into does. */
static PyObject *receive_datagram(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError,
                        "receive_datagram(watch, pair_ns, step_ns, max_age_ns, fd, buffer, drops)");
        return NULL;
    }
    PyObject *watch = args[0], *drops = args[6];
    long long pair_ns = PyLong_AsLongLong(args[1]);
    long long step_ns = PyLong_AsLongLong(args[2]);
    long long max_age_ns = PyLong_AsLongLong(args[3]);
    long fd = PyLong_AsLong(args[4]);
    if (PyErr_Occurred()) {
        return NULL;
    }
    if (fd < 0 || fd > INT32_MAX) {  /* a closed socket's -1: as recvmsg_into on it */
        errno = EBADF;
        return PyErr_SetFromErrno(PyExc_OSError);
    }
    Py_buffer view;
    if (PyObject_GetBuffer(args[5], &view, PyBUF_WRITABLE) != 0) {
        return NULL;
    }
    union {
        char bytes[CMSG_SPACE(sizeof(uint32_t)) + CMSG_SPACE(sizeof(struct timespec))];
        struct cmsghdr align;
    } control;
    struct iovec io = {view.buf, (size_t)view.len};
    struct msghdr message;
    ssize_t size = receive_one((int)fd, &io, control.bytes, sizeof(control.bytes), &message);
    int failure = errno;  /* before the release, which may change errno */
    PyBuffer_Release(&view);
    if (size == -2) {
        return NULL;
    }
    if (size < 0) {
        if (failure == EAGAIN || failure == EWOULDBLOCK) {
            Py_RETURN_NONE;
        }
        errno = failure;
        return PyErr_SetFromErrno(PyExc_OSError);
    }
    if (message.msg_controllen == 0) {
        return Py_BuildValue("(nO)", (Py_ssize_t)size, Py_None);
    }
    /* the watch's state into C and, as the read moved it, back */
    WatchState state;
    if (watch_read(watch, &state) != 0) {
        return NULL;
    }
    long long arrival = datagram_arrival(&message, pair_ns, step_ns, max_age_ns, &state);
    if (watch_write(watch, drops, &state) != 0) {
        return NULL;
    }
    if (arrival < 0) {
        return Py_BuildValue("(nO)", (Py_ssize_t)size, Py_None);
    }
    return Py_BuildValue("(nL)", (Py_ssize_t)size, arrival);
}

/* ---- every pending RDT datagram in one call ------------------------------------------- */

/* A frozen slotted dataclass as its __init__ builds it (which only sets its fields, in
 * order): builder is (type, (the slot descriptor of each field)); NULL with an error. */
static PyObject *batch_build(PyObject *builder, PyObject *const *values)
{
    PyTypeObject *type = (PyTypeObject *)PyTuple_GET_ITEM(builder, 0);
    PyObject *slots = PyTuple_GET_ITEM(builder, 1);
    PyObject *built = type->tp_alloc(type, 0);
    if (built == NULL) {
        return NULL;
    }
    for (Py_ssize_t i = 0; i < PyTuple_GET_SIZE(slots); i++) {
        PyObject *slot = PyTuple_GET_ITEM(slots, i);
        if (Py_TYPE(slot)->tp_descr_set(slot, built, values[i]) != 0) {
            Py_DECREF(built);
            return NULL;
        }
    }
    return built;
}

/* Whether builder is (type, (n member descriptors)) as batch_build takes it. */
static int batch_builder_ok(PyObject *builder, Py_ssize_t n)
{
    if (!PyTuple_Check(builder) || PyTuple_GET_SIZE(builder) != 2 ||
        !PyType_Check(PyTuple_GET_ITEM(builder, 0))) {
        return 0;
    }
    PyObject *slots = PyTuple_GET_ITEM(builder, 1);
    if (!PyTuple_Check(slots) || PyTuple_GET_SIZE(slots) != n) {
        return 0;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        if (!PyObject_TypeCheck(PyTuple_GET_ITEM(slots, i), &PyMemberDescr_Type)) {
            return 0;
        }
    }
    return 1;
}

/* A real-time record's NetFtReading(RdtRecord(rdt_sequence, ft_sequence, status, counts),
 * wrench), as NetFtDriver._decode builds it; its ft_sequence in *sequence. */
static PyObject *batch_reading(const unsigned char *p, const double *scale, PyObject *record,
                               PyObject *reading, uint32_t *sequence)
{
    uint32_t header[3];
    int32_t counts[6];
    double wrench[6];
    for (int i = 0; i < 3; i++) {
        header[i] = be32(p + 4 * i);
    }
    for (int i = 0; i < 6; i++) {
        counts[i] = (int32_t)be32(p + 12 + 4 * i);
        wrench[i] = (double)counts[i] * scale[i];  /* F = counts_F / cpf * u_F (per count) */
    }
    *sequence = header[1];
    PyObject *fields[4] = {NULL, NULL, NULL, NULL};
    PyObject *built = NULL;
    PyObject *count_tuple = PyTuple_New(6);
    if (count_tuple == NULL) {
        return NULL;
    }
    for (int i = 0; i < 6; i++) {
        PyObject *value = PyLong_FromLong(counts[i]);
        if (value == NULL) {
            goto done;
        }
        PyTuple_SET_ITEM(count_tuple, i, value);
    }
    for (int i = 0; i < 3; i++) {
        fields[i] = PyLong_FromUnsignedLong(header[i]);
        if (fields[i] == NULL) {
            goto done;
        }
    }
    fields[3] = count_tuple;
    PyObject *parts[2] = {batch_build(record, fields), NULL};
    if (parts[0] != NULL) {
        parts[1] = new_array6(wrench);
        built = parts[1] == NULL ? NULL : batch_build(reading, parts);
        Py_XDECREF(parts[1]);
        Py_DECREF(parts[0]);
    }
done:
    for (int i = 0; i < 3; i++) {
        Py_XDECREF(fields[i]);
    }
    Py_DECREF(count_tuple);
    return built;
}

/* The sequence check's common case, SequenceTracker.accept's forward branch with d equal to
 * one stride (one sample on, no gap), on the tracker's state held in C for the batch. */
typedef struct {
    int on;  /* the batch is still in order and the state fits in C */
    long long last, stride, modulus, unwrapped, rate_hz;
    uint64_t seen;  /* WINDOW = 64 bits */
    int has_rate;
} BatchOrder;

/* The attribute names this section reads and writes, interned on first use. */
enum { BATCH_LAST, BATCH_STRIDE, BATCH_MODULUS, BATCH_MAX_JUMP, BATCH_UNWRAPPED, BATCH_WINDOW,
       BATCH_SEEN, BATCH_LATE, BATCH_NAMES };
static PyObject *batch_names[BATCH_NAMES];

static int batch_intern(void)
{
    static const char *const spelled[BATCH_NAMES] = {
        "_last", "stride", "modulus", "max_jump", "_unwrapped", "WINDOW", "_seen",
        "_late_in_a_row"};
    for (int i = 0; i < BATCH_NAMES; i++) {
        if (batch_names[i] == NULL) {
            batch_names[i] = PyUnicode_InternFromString(spelled[i]);
            if (batch_names[i] == NULL) {
                return -1;
            }
        }
    }
    return 0;
}

static int batch_attr_ll(PyObject *owner, int name, long long *out)
{
    PyObject *value = PyObject_GetAttr(owner, batch_names[name]);
    if (value == NULL) {
        return -1;
    }
    int overflow = 0;
    *out = PyLong_Check(value) ? PyLong_AsLongLongAndOverflow(value, &overflow) : -1;
    int ok = PyLong_Check(value) && !overflow && !PyErr_Occurred();
    Py_DECREF(value);
    PyErr_Clear();
    return ok ? 0 : -1;
}

/* The tracker's state, or order->on = 0 when it does not fit the fast case (no reference
 * yet, a window other than 64, a stride that is a jump, numbers beyond 64 bits). */
static void batch_order_read(BatchOrder *order, PyObject *tracker, PyObject *rate_hz)
{
    long long window, max_jump;
    order->on = 0;
    PyObject *last = PyObject_GetAttr(tracker, batch_names[BATCH_LAST]);
    if (last == NULL) {
        PyErr_Clear();
        return;
    }
    int known = last != Py_None;
    Py_DECREF(last);
    if (!known || batch_attr_ll(tracker, BATCH_LAST, &order->last) != 0 ||
        batch_attr_ll(tracker, BATCH_STRIDE, &order->stride) != 0 ||
        batch_attr_ll(tracker, BATCH_MODULUS, &order->modulus) != 0 ||
        batch_attr_ll(tracker, BATCH_MAX_JUMP, &max_jump) != 0 ||
        batch_attr_ll(tracker, BATCH_UNWRAPPED, &order->unwrapped) != 0 ||
        batch_attr_ll(tracker, BATCH_WINDOW, &window) != 0 || window != 64 ||
        order->stride < 1 || order->stride > max_jump || order->modulus < 2 ||
        order->modulus > ((long long)1 << 40)) {
        return;
    }
    PyObject *seen = PyObject_GetAttr(tracker, batch_names[BATCH_SEEN]);
    if (seen == NULL || !PyLong_Check(seen)) {
        Py_XDECREF(seen);
        PyErr_Clear();
        return;
    }
    order->seen = PyLong_AsUnsignedLongLong(seen);
    Py_DECREF(seen);
    if (PyErr_Occurred()) {
        PyErr_Clear();
        return;
    }
    order->has_rate = rate_hz != Py_None;
    if (order->has_rate) {
        int overflow = 0;
        order->rate_hz = PyLong_Check(rate_hz) ? PyLong_AsLongLongAndOverflow(rate_hz, &overflow) : 0;
        if (overflow || PyErr_Occurred() || order->rate_hz <= 0) {
            PyErr_Clear();
            return;
        }
    }
    order->on = 1;
}

/* Take sequence when it is the next in order: the unwrapped counter, and the device time
 * in *device_ns (-1: none); 0 (and the batch leaves the fast case) when it is not. */
static int batch_order_next(BatchOrder *order, long long sequence, long long *device_ns)
{
    if (!order->on) {
        return 0;
    }
    long long d = ((sequence - order->last) % order->modulus + order->modulus) % order->modulus;
    if (d != order->stride || order->unwrapped > INT64_MAX - order->stride) {
        order->on = 0;
        return 0;
    }
    long long unwrapped = order->unwrapped + order->stride;
    *device_ns = -1;
    if (order->has_rate) {
        /* t_device = unwrapped counter / counter rate (floored, as //; both positive) */
        unsigned __int128 scaled = (unsigned __int128)(uint64_t)unwrapped * 1000000000u;
        unsigned __int128 t = scaled / (uint64_t)order->rate_hz;
        if (unwrapped < 0 || t > INT64_MAX) {
            order->on = 0;
            return 0;
        }
        *device_ns = (long long)t;
    }
    order->seen = (order->seen << 1) | 1;
    order->last = sequence;
    order->unwrapped = unwrapped;
    return 1;
}


/* rdt_receive_batch(watch, pair_ns, step_ns, max_age_ns, fd, buffer, drops, si_per_count,
 *                   builders, tracker, counter_rate_hz, last_stamp_ns, limit)
 *   -> (items, error, in_order, last_stamp_ns), or None
 *
 * Reference: DriverBase._receive_step's read loop over NetFtDriver._read_raw (receive_into
 * and its clocks, drop count and wall-clock watch, as receive_datagram), the real-time
 * branch of NetFtDriver._decode, and DriverBase._process's stamping and sequence check in
 * their common case. Up to limit datagrams are read without waiting, oldest first, each
 * stamped with its arrival (else the monotonic clock right after its read), never before
 * the one before it (last_stamp_ns: the newest stamp given so far):
 *     host_ns = max(arrival or now, previous host_ns)
 * The first in_order items are accepted samples, Stamped(host_ns, ft_sequence, device_ns,
 * NetFtReading(RdtRecord(...), wrench)): one-record datagrams each one stride after the
 * one before (the tracker's state moved on for them, device_ns = unwrapped * 1e9 //
 * counter_rate_hz or None). From the first datagram that is not, the rest are left to the
 * Python path as they arrived: (host_ns, ft_sequence, reading) for a one-record datagram,
 * (host_ns, None, bytes) for any other (a buffered or a malformed one). builders are the
 * (type, slot descriptors) of RdtRecord, NetFtReading and Stamped, built as their __init__
 * builds them. error is None, or the OSError that ended the reads (the datagrams read
 * before it are in items): the caller decides what a transport error does. The watch's
 * _offset_ns and steps, drops._current and the tracker are written once, after the reads.
 * The reads do not release the GIL: they never wait (MSG_DONTWAIT). None, with nothing
 * read, unless si_per_count is six float64 and builders are as said. */
static PyObject *rdt_receive_batch(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 13) {
        PyErr_SetString(PyExc_TypeError,
                        "rdt_receive_batch(watch, pair_ns, step_ns, max_age_ns, fd, buffer, "
                        "drops, si_per_count, builders, tracker, counter_rate_hz, "
                        "last_stamp_ns, limit)");
        return NULL;
    }
    PyObject *watch = args[0], *drops = args[6], *builders = args[8], *tracker = args[9];
    long long pair_ns = PyLong_AsLongLong(args[1]);
    long long step_ns = PyLong_AsLongLong(args[2]);
    long long max_age_ns = PyLong_AsLongLong(args[3]);
    long fd = PyLong_AsLong(args[4]);
    long long last_stamp = PyLong_AsLongLong(args[11]);
    Py_ssize_t limit = PyLong_AsSsize_t(args[12]);
    if (PyErr_Occurred()) {
        return NULL;
    }
    if (batch_intern() != 0) {
        return NULL;
    }
    double scale[6];
    if (read_vector(args[7], scale, 6) != 0 || !PyTuple_Check(builders) ||
        PyTuple_GET_SIZE(builders) != 3 || !batch_builder_ok(PyTuple_GET_ITEM(builders, 0), 4) ||
        !batch_builder_ok(PyTuple_GET_ITEM(builders, 1), 2) ||
        !batch_builder_ok(PyTuple_GET_ITEM(builders, 2), 4)) {
        Py_RETURN_NONE;
    }
    PyObject *record = PyTuple_GET_ITEM(builders, 0), *reading = PyTuple_GET_ITEM(builders, 1);
    PyObject *stamped = PyTuple_GET_ITEM(builders, 2);
    BatchOrder order;
    batch_order_read(&order, tracker, args[10]);
    /* the watch's state for the batch (WallClockWatch._offset_ns, steps; the drops) */
    WatchState state;
    if (watch_read(watch, &state) != 0) {
        return NULL;
    }
    Py_buffer view;
    if (PyObject_GetBuffer(args[5], &view, PyBUF_WRITABLE) != 0) {
        return NULL;
    }
    PyObject *items = PyList_New(0);
    if (items == NULL) {
        PyBuffer_Release(&view);
        return NULL;
    }
    Py_ssize_t in_order = 0;
    int failure = 0, failed = 0;
    union {
        char bytes[CMSG_SPACE(sizeof(uint32_t)) + CMSG_SPACE(sizeof(struct timespec))];
        struct cmsghdr align;
    } control;
    struct iovec io = {view.buf, (size_t)view.len};
    struct msghdr message;
    if (fd < 0 || fd > INT32_MAX) { /* a closed socket's -1: as recvmsg_into on it */
        failure = EBADF;
    }
    while (failure == 0 && PyList_GET_SIZE(items) < limit) {
        ssize_t size = receive_one((int)fd, &io, control.bytes, sizeof(control.bytes), &message);
        if (size == -2) {
            failed = 1;
            break;
        }
        if (size < 0) {
            if (errno != EAGAIN && errno != EWOULDBLOCK) {
                failure = errno;
            }
            break;
        }
        long long arrival = datagram_arrival(&message, pair_ns, step_ns, max_age_ns, &state);
        long long stamp = arrival >= 0 ? arrival : clock_ns(CLOCK_MONOTONIC);
        if (stamp < last_stamp) {
            stamp = last_stamp;
        }
        last_stamp = stamp;
        PyObject *item = NULL;
        if (size == 36) {
            uint32_t sequence;
            long long device_ns;
            PyObject *built = batch_reading((const unsigned char *)view.buf, scale, record, reading,
                                            &sequence);
            if (built != NULL && batch_order_next(&order, sequence, &device_ns)) {
                PyObject *fields[4] = {PyLong_FromLongLong(stamp),
                                       PyLong_FromUnsignedLong(sequence),
                                       device_ns < 0 ? Py_NewRef(Py_None)
                                                     : PyLong_FromLongLong(device_ns),
                                       built};
                if (fields[0] != NULL && fields[1] != NULL && fields[2] != NULL) {
                    item = batch_build(stamped, fields);
                }
                for (int i = 0; i < 4; i++) {
                    Py_XDECREF(fields[i]);
                }
                in_order += item != NULL;
            } else if (built != NULL) {
                item = Py_BuildValue("(LkN)", stamp, (unsigned long)sequence, built);
            }
        } else {
            order.on = 0;
            PyObject *raw = PyBytes_FromStringAndSize((const char *)view.buf, size);
            item = raw == NULL ? NULL : Py_BuildValue("(LON)", stamp, Py_None, raw);
        }
        if (item == NULL || PyList_Append(items, item) != 0) {
            Py_XDECREF(item);
            failed = 1;
            break;
        }
        Py_DECREF(item);
    }
    PyBuffer_Release(&view);
    /* the state the reads moved, written even when a Python error ends them */
    PyObject *type, *value, *traceback;
    PyErr_Fetch(&type, &value, &traceback);
    int written = watch_write(watch, drops, &state);
    if (in_order > 0 && !failed) {
        /* not after a failure: its items are dropped, and the tracker, left behind them,
         * counts them as a gap when the next sample comes */
        written |= set_taken(tracker, batch_names[BATCH_LAST], PyLong_FromLongLong(order.last));
        written |= set_taken(tracker, batch_names[BATCH_SEEN],
                             PyLong_FromUnsignedLongLong(order.seen));
        written |= set_taken(tracker, batch_names[BATCH_UNWRAPPED],
                             PyLong_FromLongLong(order.unwrapped));
        written |= set_taken(tracker, batch_names[BATCH_LATE], PyLong_FromLong(0));
    }
    if (type != NULL) {
        PyErr_Restore(type, value, traceback);
    }
    if (failed || written) {
        Py_DECREF(items);
        return NULL;
    }
    PyObject *error = Py_None;
    if (failure != 0) {
        errno = failure;
        PyErr_SetFromErrno(PyExc_OSError);
        PyObject *exc_type, *exc_tb;
        PyErr_Fetch(&exc_type, &error, &exc_tb);
        PyErr_NormalizeException(&exc_type, &error, &exc_tb);
        Py_XDECREF(exc_type);
        Py_XDECREF(exc_tb);
        return Py_BuildValue("(NNnL)", items, error, in_order, last_stamp);
    }
    return Py_BuildValue("(NOnL)", items, error, in_order, last_stamp);
}

/* ---- tracker: a continuous probe result's samples, a pose's floats for the sync ------ */

static PyObject *tracker_shape_three, *tracker_shape_four_by_four;

/* A little-endian int32 and float64 of the packet (the wire's byte order on any host). */
static long read_le_int32(const unsigned char *p)
{
    uint32_t u = (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 |
                 (uint32_t)p[3] << 24;
    return (long)(int32_t)u;
}

static double read_le_double(const unsigned char *p)
{
    uint64_t u = 0;
    for (int i = 7; i >= 0; i--) {
        u = u << 8 | p[i];
    }
    double d;
    memcpy(&d, &u, sizeof d);
    return d;
}

enum { PROBE_RECORD_SIZE = 212, PROBE_RECORD_INTS = 5, PROBE_HEADER_SIZE = 68,
       PROBE_PACKET_TYPE = 5, PROBE_MAX_PACKET_SIZE = 4 * 1024 * 1024 };

/* Whether the record at p is the common one (see probe_samples). */
static int probe_record_usable(const unsigned char *p, double scale, double tolerance)
{
    long status = read_le_int32(p), rotation = read_le_int32(p + 8);
    const unsigned char *d = p + 4 * PROBE_RECORD_INTS;
    double px = read_le_double(d) * scale, py = read_le_double(d + 8) * scale;
    double pz = read_le_double(d + 16) * scale;
    double w = read_le_double(d + 80), x = read_le_double(d + 88);
    double y = read_le_double(d + 96), z = read_le_double(d + 104);
    double norm = sqrt(w * w + x * x + y * y + z * z);
    return (rotation & 0x7f) == 1 && status != 2 && status != 3 && isfinite(px) &&
           isfinite(py) && isfinite(pz) && fabs(norm - 1.0) <= tolerance;
}

/* The sample of a usable record at p (see probe_samples), its device time in *device_ns. */
static PyObject *probe_record_sample(const unsigned char *p, double scale, PyObject *sample_type,
                                     PyObject *ok_status, long long *device_ns)
{
    double xyz[3] = {read_le_double(p + 4 * PROBE_RECORD_INTS) * scale,
                     read_le_double(p + 4 * PROBE_RECORD_INTS + 8) * scale,
                     read_le_double(p + 4 * PROBE_RECORD_INTS + 16) * scale};
    const unsigned char *q = p + 4 * PROBE_RECORD_INTS + 80;
    double w = read_le_double(q), x = read_le_double(q + 8);
    double y = read_le_double(q + 16), z = read_le_double(q + 24);
    double norm = sqrt(w * w + x * x + y * y + z * z);
    w = w / norm;
    x = x / norm;
    y = y / norm;
    z = z / norm;
    double A[16] = {
        1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y), xyz[0],
        2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x), xyz[1],
        2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y), xyz[2],
        0.0, 0.0, 0.0, 1.0,
    };
    /* lTime1, lTime2 are int32: the product fits an int64 */
    *device_ns =
        (long long)read_le_int32(p + 12) * 1000000000LL + (long long)read_le_int32(p + 16) * 1000LL;
    PyObject *raw = PyBytes_FromStringAndSize((const char *)p, PROBE_RECORD_SIZE);
    PyObject *pose = raw == NULL ? NULL : new_array(tracker_shape_four_by_four, A, 16);
    PyObject *position = pose == NULL ? NULL : new_array(tracker_shape_three, xyz, 3);
    PyObject *sample = NULL;
    if (position != NULL) {
        PyObject *sample_args[5] = {ok_status, pose, position, Py_None, raw};
        sample = PyObject_Vectorcall(sample_type, sample_args, 5, NULL);
    }
    Py_XDECREF(raw);
    Py_XDECREF(pose);
    Py_XDECREF(position);
    return sample;
}

static int tracker_shapes(void)
{
    if (tracker_shape_three == NULL) {
        tracker_shape_three = Py_BuildValue("(i)", 3);
        tracker_shape_four_by_four = Py_BuildValue("(ii)", 4, 4);
        if (tracker_shape_three == NULL || tracker_shape_four_by_four == NULL) {
            Py_CLEAR(tracker_shape_three);
            Py_CLEAR(tracker_shape_four_by_four);
            return -1;
        }
    }
    return 0;
}

/* probe_samples(buffer, offset, count, packet_status, length_scale, tolerance, sample_type,
 *               ok_status) -> [(sample, device_ns), ...] or None
 *
 * Reference: emscon.fast_tracker_sample on each record of emscon_codec.probe_meas_value
 * (PROBE_MEAS_VALUE_T.unpack_from(buffer, offset + 212 k), k < count), and the device
 * time of EmsconDriver._on_record:
 *     t_device = lTime1 * 1e9 + lTime2 * 1e3  [ns];   p = p_unit * length_scale
 *     |q| = sqrt(w^2 + x^2 + y^2 + z^2), |(|q| - 1)| <= tolerance;  q <- q / |q|
 *     A_LT_T = [[R(q), p], [0, 1]]  ((4, 4) float64);  position_m = p  ((3,) float64)
 * sample = sample_type(ok_status, A_LT_T, position_m, None, the record's 212 bytes): the
 * record itself is decoded from its bytes when read (emscon.ReceivedTrackerSample). None
 * (the Python path then decides every record) unless the packet status is ALL_OK (0) and
 * every record is the common one: 6D valid without an error flag (lRotationStatus & 0x7f
 * == 1), a measurement status other than SPEED_EXCEEDED (2) and PRISM_ERROR (3), a finite
 * position and a unit quaternion; also None when buffer is not bytes or too short. */
static PyObject *probe_samples(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 8) {
        PyErr_SetString(PyExc_TypeError,
                        "probe_samples(buffer, offset, count, packet_status, length_scale, "
                        "tolerance, sample_type, ok_status)");
        return NULL;
    }
    PyObject *buffer = args[0], *sample_type = args[6], *ok_status = args[7];
    Py_ssize_t offset = PyLong_AsSsize_t(args[1]);
    Py_ssize_t count = PyLong_AsSsize_t(args[2]);
    long packet_status = PyLong_AsLong(args[3]);
    double scale = PyFloat_AsDouble(args[4]);
    double tolerance = PyFloat_AsDouble(args[5]);
    if (PyErr_Occurred()) {
        PyErr_Clear();
        Py_RETURN_NONE;
    }
    if (!PyBytes_CheckExact(buffer) || packet_status != 0 || offset < 0 || count < 0 ||
        count > (PyBytes_GET_SIZE(buffer) - offset) / PROBE_RECORD_SIZE) {
        Py_RETURN_NONE;
    }
    if (tracker_shapes() != 0) {
        return NULL;
    }
    const unsigned char *base = (const unsigned char *)PyBytes_AS_STRING(buffer) + offset;
    /* every record is checked before any object is built */
    for (Py_ssize_t k = 0; k < count; k++) {
        if (!probe_record_usable(base + k * PROBE_RECORD_SIZE, scale, tolerance)) {
            Py_RETURN_NONE;
        }
    }
    PyObject *out = PyList_New(count);
    if (out == NULL) {
        return NULL;
    }
    for (Py_ssize_t k = 0; k < count; k++) {
        long long device_ns;
        PyObject *sample = probe_record_sample(base + k * PROBE_RECORD_SIZE, scale, sample_type,
                                               ok_status, &device_ns);
        PyObject *item = sample == NULL ? NULL : Py_BuildValue("(NL)", sample, device_ns);
        if (item == NULL) {
            Py_DECREF(out);
            return NULL;
        }
        PyList_SET_ITEM(out, k, item);
    }
    return out;
}

/* The records of chunk when it is whole continuous probe packets of usable records and
 * nothing else: their number, their offsets in offsets[] (up to room), or -1. A packet is
 * as emscon_codec.probe_records_at takes it: lPacketSize (int32 at 0) = 68 + 212 N,
 * packet type (at 4) CONTINUOUS_PROBE_MEAS_RESULT (5), status (at 8) ALL_OK (0), N (at 12),
 * at most MAX_PACKET_SIZE, whole within the chunk. */
static Py_ssize_t probe_chunk_records(const unsigned char *chunk, Py_ssize_t length, double scale,
                                      double tolerance, Py_ssize_t *offsets, Py_ssize_t room)
{
    Py_ssize_t at = 0, records = 0;
    while (at < length) {
        if (length - at < PROBE_HEADER_SIZE) {
            return -1;
        }
        const unsigned char *p = chunk + at;
        long size = read_le_int32(p), type = read_le_int32(p + 4);
        long status = read_le_int32(p + 8), count = read_le_int32(p + 12);
        /* the count bounded first: the size it implies is then small */
        if (type != PROBE_PACKET_TYPE || status != 0 || count < 0 || count > room - records ||
            size != PROBE_HEADER_SIZE + (long long)count * PROBE_RECORD_SIZE ||
            size > PROBE_MAX_PACKET_SIZE || size > length - at) {
            return -1;
        }
        for (long k = 0; k < count; k++) {
            Py_ssize_t offset = at + PROBE_HEADER_SIZE + k * PROBE_RECORD_SIZE;
            if (!probe_record_usable(chunk + offset, scale, tolerance)) {
                return -1;
            }
            offsets[records++] = offset;
        }
        at += size;
    }
    return records;
}

/* probe_batch(chunk, length_scale, tolerance, sample_type, ok_status, stamped, tracker,
 *             host_ns, emitted, modulus, last_record_ns, period_ns)
 *   -> (items, emitted, last_record_ns, gaps, regressions), or None
 *
 * Reference: what DriverBase._process does with one chunk the tracker's socket gave, when
 * nothing is buffered before it: EmsconDriver._decode (ReplyStream.next_probe_packet, then
 * probe_samples per packet), EmsconDriver._count_record and _emit per record, and
 * DriverBase._stamp_accepted in its common case. It answers when the chunk is whole
 * continuous probe packets of usable records (probe_chunk_records) -- the stream while
 * measuring -- and the driver's sequence check takes each of its numbers as the next in
 * order; else None, with nothing changed. Per record, k counted from 0:
 *     sequence = (emitted + k) mod modulus       (EmsconDriver._emit)
 *     step = t_device - last_record_ns:  step <= 0 a regression (last_record_ns kept),
 *         else gaps += max(0, (step + period // 2) // period - 1), last_record_ns = t_device
 * items are Stamped(host_ns, sequence, t_device, sample) (stamped: its builder, as
 * rdt_receive_batch's), sample as probe_samples builds it; the tracker's state moves on
 * for them (written once, at the end). The caller counts the records, their status (every
 * one PoseStatus.OK), the gaps and regressions, and keeps emitted and last_record_ns
 * (None: no record yet). At most 512 records a chunk (a read of 64 KiB holds 309). */
static PyObject *probe_batch(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    enum { MAX_RECORDS = 512 }; /* a 64 KiB read holds at most 309 */
    if (nargs != 12) {
        PyErr_SetString(PyExc_TypeError,
                        "probe_batch(chunk, length_scale, tolerance, sample_type, ok_status, "
                        "stamped, tracker, host_ns, emitted, modulus, last_record_ns, "
                        "period_ns)");
        return NULL;
    }
    PyObject *chunk = args[0], *sample_type = args[3], *ok_status = args[4];
    PyObject *stamped = args[5], *tracker = args[6], *host = args[7];
    double scale = PyFloat_AsDouble(args[1]);
    double tolerance = PyFloat_AsDouble(args[2]);
    int overflow = 0, has_last = args[10] != Py_None;
    long long emitted = PyLong_Check(args[8]) ? PyLong_AsLongLongAndOverflow(args[8], &overflow) : -1;
    long long modulus = PyLong_Check(args[9]) ? PyLong_AsLongLongAndOverflow(args[9], &overflow) : -1;
    long long last = !has_last ? 0
                     : PyLong_Check(args[10]) ? PyLong_AsLongLongAndOverflow(args[10], &overflow)
                                              : (overflow = 1, 0);
    long long period = PyLong_Check(args[11]) ? PyLong_AsLongLongAndOverflow(args[11], &overflow) : -1;
    if (PyErr_Occurred() || overflow) {
        PyErr_Clear();
        Py_RETURN_NONE;
    }
    /* the sums below stay within int64: a record's time is below 2^31 s (int32 fields) */
    if (!PyBytes_CheckExact(chunk) || !PyLong_Check(host) || emitted < 0 || modulus < 2 ||
        emitted > INT64_MAX - MAX_RECORDS || period <= 0 || period > ((long long)1 << 60) ||
        (has_last && (last < -((long long)1 << 62) || last > ((long long)1 << 62))) ||
        !batch_builder_ok(stamped, 4) || batch_intern() != 0) {
        PyErr_Clear();
        Py_RETURN_NONE;
    }
    if (tracker_shapes() != 0) {
        return NULL;
    }
    const unsigned char *bytes = (const unsigned char *)PyBytes_AS_STRING(chunk);
    Py_ssize_t offsets[MAX_RECORDS];
    Py_ssize_t count =
        probe_chunk_records(bytes, PyBytes_GET_SIZE(chunk), scale, tolerance, offsets, MAX_RECORDS);
    if (count < 0) {
        Py_RETURN_NONE;
    }
    /* every number the sequence check's fast case, before anything is built */
    BatchOrder order;
    batch_order_read(&order, tracker, Py_None);
    long long unused;
    for (Py_ssize_t k = 0; k < count; k++) {
        if (!batch_order_next(&order, (emitted + k) % modulus, &unused)) {
            Py_RETURN_NONE;
        }
    }
    PyObject *items = PyList_New(count);
    if (items == NULL) {
        return NULL;
    }
    long long gaps = 0, regressions = 0;
    for (Py_ssize_t k = 0; k < count; k++) {
        long long device_ns;
        PyObject *sample = probe_record_sample(bytes + offsets[k], scale, sample_type, ok_status,
                                               &device_ns);
        if (has_last && device_ns - last <= 0) {
            regressions += 1;
        } else {
            if (has_last) {
                long long missing = (device_ns - last + period / 2) / period - 1;
                gaps += missing > 0 ? missing : 0;
            }
            last = device_ns;
            has_last = 1;
        }
        PyObject *fields[4] = {host, PyLong_FromLongLong((emitted + k) % modulus),
                               PyLong_FromLongLong(device_ns), sample};
        PyObject *item = sample == NULL || fields[1] == NULL || fields[2] == NULL
                             ? NULL
                             : batch_build(stamped, fields);
        Py_XDECREF(fields[1]);
        Py_XDECREF(fields[2]);
        Py_XDECREF(sample);
        if (item == NULL) {
            Py_DECREF(items);
            return NULL;
        }
        PyList_SET_ITEM(items, k, item);
    }
    if (count > 0 &&
        (set_taken(tracker, batch_names[BATCH_LAST], PyLong_FromLongLong(order.last)) |
         set_taken(tracker, batch_names[BATCH_SEEN], PyLong_FromUnsignedLongLong(order.seen)) |
         set_taken(tracker, batch_names[BATCH_UNWRAPPED], PyLong_FromLongLong(order.unwrapped)) |
         set_taken(tracker, batch_names[BATCH_LATE], PyLong_FromLong(0)))) {
        Py_DECREF(items);
        return NULL;
    }
    PyObject *last_obj = has_last ? PyLong_FromLongLong(last) : Py_NewRef(Py_None);
    if (last_obj == NULL) {
        Py_DECREF(items);
        return NULL;
    }
    return Py_BuildValue("(NLNLL)", items, emitted + count, last_obj, gaps, regressions);
}

/* pose_floats(A_P_S) -> (w, x, y, z, px, py, pz) or None
 *
 * Reference: sync._pose_floats (quaternion_from_matrix_floats, Shepperd's method, on the
 * rotation block; the translation column). A_P_S a (4, 4) float64 buffer, any strides;
 * None for anything else. The reference raises for no such matrix (see below). */
static PyObject *pose_floats(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 1) {
        PyErr_SetString(PyExc_TypeError, "pose_floats(A_P_S)");
        return NULL;
    }
    double m[16];
    if (read_buffer(args[0], m, 4, 4) != 0) {
        Py_RETURN_NONE;
    }
    double r00 = m[0], r01 = m[1], r02 = m[2], r10 = m[4], r11 = m[5], r12 = m[6];
    double r20 = m[8], r21 = m[9], r22 = m[10];
    double trace = r00 + r11 + r22, root, s, w, x, y, z;
    if (trace > 0.0) {
        root = 1.0 + trace;
    } else if (r00 > r11 && r00 > r22) {
        root = 1.0 + r00 - r11 - r22;
    } else if (r11 > r22) {
        root = 1.0 + r11 - r00 - r22;
    } else {
        root = 1.0 + r22 - r00 - r11;
    }
    /* root >= 1 for finite entries (the largest diagonal term is at least a third of the
     * trace), so s >= 2 and the norm >= s / 4: nothing here divides by zero */
    s = 2.0 * sqrt(root);
    if (trace > 0.0) { /* s = 4 w */
        w = 0.25 * s, x = (r21 - r12) / s, y = (r02 - r20) / s, z = (r10 - r01) / s;
    } else if (r00 > r11 && r00 > r22) { /* s = 4 x */
        w = (r21 - r12) / s, x = 0.25 * s, y = (r01 + r10) / s, z = (r02 + r20) / s;
    } else if (r11 > r22) { /* s = 4 y */
        w = (r02 - r20) / s, x = (r01 + r10) / s, y = 0.25 * s, z = (r12 + r21) / s;
    } else { /* s = 4 z */
        w = (r10 - r01) / s, x = (r02 + r20) / s, y = (r12 + r21) / s, z = 0.25 * s;
    }
    double n = 1.0 / sqrt(w * w + x * x + y * y + z * z);
    return Py_BuildValue("(ddddddd)", w * n, x * n, y * n, z * n, m[3], m[7], m[11]);
}

/* ---- the module ---------------------------------------------------------------------- */

static PyMethodDef methods[] = {
    {"rdt_record", (PyCFunction)(void (*)(void))rdt_record, METH_FASTCALL,
     "One real-time RDT record and its scaled wrench, or None (see the C source)."},
    {"kalman_steady_step", (PyCFunction)(void (*)(void))kalman_steady_step, METH_FASTCALL,
     "One steady-state Kalman step of six channels in place, or None (see the C source)."},
    {"gravity_compensate", (PyCFunction)(void (*)(void))gravity_compensate, METH_FASTCALL,
     "The external wrench at a pose, or None (see the C source)."},
    {"encode_wrench_sample", (PyCFunction)(void (*)(void))encode_wrench_sample, METH_FASTCALL,
     "WrenchSample's protobuf bytes, or None (see the C source)."},
    {"receive_datagram", (PyCFunction)(void (*)(void))receive_datagram, METH_FASTCALL,
     "One UDP datagram, its drop count and arrival stamp, or None (see the C source)."},
    {"rdt_receive_batch", (PyCFunction)(void (*)(void))rdt_receive_batch, METH_FASTCALL,
     "Every pending RDT datagram, stamped and decoded, or None (see the C source)."},
    {"probe_samples", (PyCFunction)(void (*)(void))probe_samples, METH_FASTCALL,
     "The tracker samples of a continuous probe result's records, or None (see the C source)."},
    {"probe_batch", (PyCFunction)(void (*)(void))probe_batch, METH_FASTCALL,
     "A chunk of continuous probe packets, decoded, numbered and stamped, or None (see the "
     "C source)."},
    {"pose_floats", (PyCFunction)(void (*)(void))pose_floats, METH_FASTCALL,
     "A pose's quaternion and position as floats, or None (see the C source)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "ftbridge._sample_core",
    "The compiled per-sample core (ftbridge.sample_core chooses it or the Python path).", -1,
    methods,
};

PyMODINIT_FUNC PyInit__sample_core(void)
{
    PyObject *numpy = PyImport_ImportModule("numpy");
    if (numpy == NULL) {
        return NULL;
    }
    numpy_empty = PyObject_GetAttrString(numpy, "empty");
    Py_DECREF(numpy);
    if (numpy_empty == NULL) {
        return NULL;
    }
    shape_six = Py_BuildValue("(i)", 6);
    str_current = PyUnicode_InternFromString("_current");
    str_offset_ns = PyUnicode_InternFromString("_offset_ns");
    str_steps = PyUnicode_InternFromString("steps");
    if (shape_six == NULL || str_current == NULL || str_offset_ns == NULL || str_steps == NULL) {
        return NULL;
    }
    PyObject *created = PyModule_Create(&module);
    if (created == NULL || add_stream_clock_type(created) != 0 ||
        add_pose_sync_type(created) != 0 || add_ft_step_type(created) != 0) {
        Py_XDECREF(created);
        return NULL;
    }
    return created;
}
