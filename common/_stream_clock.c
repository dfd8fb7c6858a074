/* The compiled twin of ftbridge.daemon.runtime.clock.StreamClock, for streams whose device
 * time never wraps (ClockConfig.modulus None: every clock of the pipeline).
 *
 * StreamClockCore holds the model's whole state and runs StreamClock.update, restart,
 * settled and the block fit (lower_envelope_line) operation for operation in the same order
 * on IEEE doubles, so every estimate is the reference's bit for bit; clock.py's
 * CompiledStreamClock adds the configuration and state() on top of it, from snapshot().
 * Python ints become int64: a sample whose device time or host stamp, or their difference
 * from the model's reference, lies beyond +-9.2e18 ns raises OverflowError (where the
 * Python model would go on with big integers), which no clock of ours reaches (ns since
 * boot, or since 1970).
 * The mean abscissa of the fit is math.fsum's (called, a few times a second), so that the
 * line is the reference's too. See clock.py for the model and its equations.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <string.h>

#include "_stream_clock.h"

typedef struct {
    double x, y;
} Point;

typedef struct {
    PyObject_HEAD
    int initialised; /* __init__ succeeded */
    /* configuration (ns) */
    double ns_per_tick, block_ns, window_ns, settle_ns, step_ns, late_ns;
    long long latency_ns;
    /* counters, kept over re-acquisitions */
    long long samples, late, queued, restarts;
    /* the reference and the newest sample */
    int has_ref;
    long long ref_ticks, ref_host, unwrapped, host;
    double x;
    /* the newest sample, while it may still become a block minimum */
    int has_candidate;
    Point candidate;
    double lag, a, b;
    /* block minima in the fit, oldest first: minima[head .. head + count) */
    Point *minima;
    Py_ssize_t head, count, capacity;
    /* the open block */
    double block_start, block_key, block_sum, block_max;
    int has_block_min;
    Point block_min;
    long long block_count;
    double jitter_mean, jitter_max;
    /* a run of blocks with a raised floor */
    int has_raised_since;
    double raised_since, raised_low, raised_high;
} StreamClockCore;

static PyObject *math_fsum; /* math.fsum */

/* ---- the model (clock.py's StreamClock, method for method) --------------------------- */

static void open_block(StreamClockCore *c, double x)
{
    c->block_start = x;
    c->has_block_min = 0;
    c->block_key = INFINITY;
    c->block_sum = 0.0;
    c->block_max = 0.0;
    c->block_count = 0;
}

static void acquire_state(StreamClockCore *c)
{
    c->has_ref = 0;
    c->ref_ticks = c->ref_host = c->unwrapped = c->host = 0;
    c->x = 0.0;
    c->has_candidate = 0;
    c->lag = c->a = c->b = 0.0;
    c->head = c->count = 0;
    open_block(c, 0.0);
    c->jitter_mean = c->jitter_max = 0.0;
    c->has_raised_since = 0;
    c->raised_low = c->raised_high = 0.0;
}

static double span_ns(const StreamClockCore *c)
{
    if (c->count == 0) {
        return 0.0;
    }
    return c->minima[c->head + c->count - 1].x - c->minima[c->head].x;
}

static int settled(const StreamClockCore *c) { return span_ns(c) >= c->settle_ns; }

static long long take_reference(StreamClockCore *c, long long device, long long host)
{
    /* the caller checked that host - latency_ns fits */
    c->has_ref = 1;
    c->ref_ticks = device;
    c->ref_host = host;
    c->host = host;
    c->unwrapped = device;
    c->has_block_min = 1;
    c->block_min.x = c->block_min.y = 0.0;
    c->block_key = 0.0;
    c->block_count = 1;
    return host - c->latency_ns;
}

static long long reacquire(StreamClockCore *c, long long device, long long host)
{
    if (settled(c)) {
        c->restarts += 1;
    }
    acquire_state(c);
    return take_reference(c, device, host);
}

/* Python's max(a, b) and min(a, b) of two floats: the first unless the second is beyond. */
static double py_max(double a, double b) { return b > a ? b : a; }
static double py_min(double a, double b) { return b < a ? b : a; }

/* lower_envelope_line over the minima: 0, or -1 with an exception set (fsum failed). */
static int fit_line(StreamClockCore *c)
{
    Py_ssize_t n = c->count;
    /* a copy of the minima and room for their hull: the fsum call below runs Python,
     * during which nothing may hold a pointer into the clock's own buffer */
    Point *points = PyMem_Malloc(2 * (size_t)n * sizeof(Point));
    if (points == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    memcpy(points, c->minima + c->head, (size_t)n * sizeof(Point));
    Point *hull = points + n;
    /* Andrew's monotone chain, the lower hull: a point where the walk does not turn
     * counter-clockwise is dropped; cross = (p - o) x (q - o) */
    Py_ssize_t h = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        Point q = points[i];
        while (h >= 2) {
            Point o = hull[h - 2], p = hull[h - 1];
            if ((p.x - o.x) * (q.y - o.y) - (p.y - o.y) * (q.x - o.x) > 0.0) {
                break;
            }
            h--;
        }
        hull[h++] = q;
    }
    if (h == 1) {
        c->a = hull[0].y;
        c->b = 0.0;
        PyMem_Free(points);
        return 0;
    }
    /* x_bar = fsum(x_i) / n; the optimum is the hull edge above it */
    PyObject *xs = PyTuple_New(n);
    if (xs == NULL) {
        PyMem_Free(points);
        return -1;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *value = PyFloat_FromDouble(points[i].x);
        if (value == NULL) {
            Py_DECREF(xs);
            PyMem_Free(points);
            return -1;
        }
        PyTuple_SET_ITEM(xs, i, value);
    }
    PyObject *total = PyObject_CallOneArg(math_fsum, xs);
    Py_DECREF(xs);
    if (total == NULL) {
        PyMem_Free(points);
        return -1;
    }
    double x_bar = PyFloat_AsDouble(total) / (double)n;
    Py_DECREF(total);
    Py_ssize_t edge = h - 1;
    for (Py_ssize_t k = 1; k < h; k++) {
        if (hull[k].x >= x_bar) {
            edge = k;
            break;
        }
    }
    Point p0 = hull[edge - 1], p1 = hull[edge];
    double b = (p1.y - p0.y) / (p1.x - p0.x);
    c->a = p0.y - b * p0.x;
    c->b = b;
    PyMem_Free(points);
    return 0;
}

static int append_minimum(StreamClockCore *c, Point p)
{
    if (c->head + c->count == c->capacity) {
        if (c->head > 0) { /* slide the window to the front */
            memmove(c->minima, c->minima + c->head, (size_t)c->count * sizeof(Point));
            c->head = 0;
        } else {
            Py_ssize_t capacity = c->capacity ? 2 * c->capacity : 64;
            Point *grown = PyMem_Realloc(c->minima, (size_t)capacity * sizeof(Point));
            if (grown == NULL) {
                PyErr_NoMemory();
                return -1;
            }
            c->minima = grown;
            c->capacity = capacity;
        }
    }
    c->minima[c->head + c->count++] = p;
    return 0;
}

/* _close_block: 1 the block is closed (fitted, or its raised floor noted), 0 the device
 * clock stepped back (the caller re-acquires), -1 with an exception set. */
static int close_block(StreamClockCore *c, double x)
{
    if (c->has_block_min) {
        double floor_ns = c->block_key - c->a;
        if (floor_ns > c->step_ns && settled(c)) {
            if (!c->has_raised_since ||
                py_max(c->raised_high, floor_ns) - py_min(c->raised_low, floor_ns) > c->step_ns) {
                c->has_raised_since = 1;
                c->raised_since = c->block_start;
                c->raised_low = c->raised_high = floor_ns;
            } else {
                c->raised_low = py_min(c->raised_low, floor_ns);
                c->raised_high = py_max(c->raised_high, floor_ns);
                if (x - c->raised_since > c->late_ns) {
                    return 0;
                }
            }
        } else {
            c->has_raised_since = 0;
            if (append_minimum(c, c->block_min) != 0) {
                return -1;
            }
            while (c->count > 2 && x - c->minima[c->head].x > c->window_ns) {
                c->head++;
                c->count--;
            }
            if (fit_line(c) != 0) {
                return -1;
            }
        }
    }
    if (c->block_count) {
        c->jitter_mean = c->block_sum / (double)c->block_count;
        c->jitter_max = c->block_max;
    }
    open_block(c, x);
    return 1;
}

static int too_far(void)
{
    PyErr_SetString(PyExc_OverflowError,
                    "a clock sample beyond the int64 range of nanoseconds from the model's");
    return -1;
}

/* StreamClock.update without a modulus: 0 and *out, or -1 with an exception set. */
static int update(StreamClockCore *c, long long device, long long host, long long *out)
{
    c->samples += 1;
    long long acquired, step, ticks, since_ref, since_last;
    /* every difference below as an int64 (a re-acquisition takes the sample as the
     * reference: host - latency), or OverflowError */
    if (__builtin_sub_overflow(host, c->latency_ns, &acquired)) {
        return too_far();
    }
    if (!c->has_ref) {
        *out = take_reference(c, device, host);
        return 0;
    }
    if (__builtin_sub_overflow(device, c->unwrapped, &step)) {
        return too_far();
    }
    if (step < 0) {
        *out = reacquire(c, device, host);
        return 0;
    }
    long long unwrapped = device;
    if (__builtin_sub_overflow(unwrapped, c->ref_ticks, &ticks) ||
        __builtin_sub_overflow(host, c->ref_host, &since_ref) ||
        __builtin_sub_overflow(host, c->host, &since_last) ||
        __builtin_mul_overflow(since_last, 2, &since_last)) {
        return too_far();
    }
    double a = c->a, b = c->b;
    double x = (double)ticks * c->ns_per_tick;
    /* the previous sample waited in a queue with this one: 2 (h_k - h_(k-1)) < x_k - x_(k-1) */
    int behind = (double)since_last < x - c->x;
    /* y = h - h_ref - x; residual = y - (a + b x) >= 0 for a consistent sample */
    double y = (double)since_ref - x;
    if (y - (a + b * x) < -c->step_ns) {
        *out = reacquire(c, device, host);
        return 0;
    }
    if (c->has_candidate) {
        c->has_candidate = 0;
        if (behind) {
            c->queued += 1;
        } else if (c->candidate.y - b * c->candidate.x < c->block_key) {
            c->block_key = c->candidate.y - b * c->candidate.x;
            c->has_block_min = 1;
            c->block_min = c->candidate;
        }
    }
    if (x - c->block_start >= c->block_ns) {
        int closed = close_block(c, x);
        if (closed < 0) {
            return -1;
        }
        if (closed == 0) {
            *out = reacquire(c, device, host);
            return 0;
        }
    }
    a = c->a;
    b = c->b;
    double residual = y - (a + b * x);
    if (residual < 0.0) {
        /* fast downward update: the line through this sample, with the same slope */
        a = c->a = y - b * x;
        residual = 0.0;
    }
    if (residual > c->late_ns) {
        c->late += 1;
    }
    c->has_candidate = 1;
    c->candidate.x = x;
    c->candidate.y = y;
    c->block_sum += residual;
    c->block_count += 1;
    if (residual > c->block_max) {
        c->block_max = residual;
    }
    c->unwrapped = unwrapped;
    c->x = x;
    c->host = host;
    c->lag = residual;
    /* t_acq = h_ref + x + a + b x - latency; round() is half to even, as Python's */
    double offset = nearbyint(x + a + b * x);
    if (!(fabs(offset) < 9.2e18) || __builtin_add_overflow(c->ref_host, (long long)offset, out) ||
        __builtin_sub_overflow(*out, c->latency_ns, out)) {
        return too_far();
    }
    return 0;
}

/* ---- the type ------------------------------------------------------------------------ */

static int core_init(StreamClockCore *self, PyObject *args, PyObject *kwargs)
{
    static char *names[] = {"ns_per_tick", "block_ns", "window_ns", "settle_ns", "step_ns",
                            "late_ns", "latency_ns", NULL};
    double ns_per_tick, block_ns, window_ns, settle_ns, step_ns, late_ns;
    long long latency_ns;
    if (!PyArg_ParseTupleAndKeywords(args, kwargs, "ddddddL", names, &ns_per_tick, &block_ns,
                                     &window_ns, &settle_ns, &step_ns, &late_ns, &latency_ns)) {
        return -1; /* a model built before is left as it was */
    }
    self->ns_per_tick = ns_per_tick;
    self->block_ns = block_ns;
    self->window_ns = window_ns;
    self->settle_ns = settle_ns;
    self->step_ns = step_ns;
    self->late_ns = late_ns;
    self->latency_ns = latency_ns;
    self->samples = self->late = self->queued = self->restarts = 0;
    acquire_state(self);
    self->initialised = 1;
    return 0;
}

static int check_initialised(const StreamClockCore *self)
{
    if (!self->initialised) {
        PyErr_SetString(PyExc_RuntimeError, "StreamClockCore.__init__ was not called");
        return -1;
    }
    return 0;
}

static void core_dealloc(StreamClockCore *self)
{
    PyMem_Free(self->minima);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyObject *core_update(StreamClockCore *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "update(device_ticks, host_ns)");
        return NULL;
    }
    if (check_initialised(self) != 0) {
        return NULL;
    }
    long long device = PyLong_AsLongLong(args[0]);
    if (device == -1 && PyErr_Occurred()) {
        return NULL;
    }
    long long host = PyLong_AsLongLong(args[1]);
    if (host == -1 && PyErr_Occurred()) {
        return NULL;
    }
    long long out;
    if (update(self, device, host, &out) != 0) {
        return NULL;
    }
    return PyLong_FromLongLong(out);
}

static PyObject *core_restart(StreamClockCore *self, PyObject *unused)
{
    if (check_initialised(self) != 0) {
        return NULL;
    }
    if (self->has_ref) {
        self->restarts += 1;
    }
    acquire_state(self);
    Py_RETURN_NONE;
}

static PyObject *core_snapshot(StreamClockCore *self, PyObject *unused)
{
    if (check_initialised(self) != 0) {
        return NULL;
    }
    /* what state() reads: (has_ref, ref_ticks, ref_host, a, b, x, span_ns, jitter_mean,
     * jitter_max, lag, samples, late, queued, restarts) */
    return Py_BuildValue("(OLLddddddd LLLL)", self->has_ref ? Py_True : Py_False,
                         self->ref_ticks, self->ref_host, self->a, self->b, self->x,
                         span_ns(self), self->jitter_mean, self->jitter_max, self->lag,
                         self->samples, self->late, self->queued, self->restarts);
}

static PyObject *core_settled(StreamClockCore *self, void *unused)
{
    if (check_initialised(self) != 0) {
        return NULL;
    }
    return PyBool_FromLong(settled(self));
}

static PyMethodDef core_methods[] = {
    {"update", (PyCFunction)(void (*)(void))core_update, METH_FASTCALL,
     "Add one sample; its estimated acquisition time (StreamClock.update)."},
    {"restart", (PyCFunction)core_restart, METH_NOARGS,
     "Forget the model; the next sample is the new reference (StreamClock.restart)."},
    {"snapshot", (PyCFunction)core_snapshot, METH_NOARGS,
     "The fields StreamClock.state reads, as a tuple (see the C source)."},
    {NULL, NULL, 0, NULL},
};

static PyGetSetDef core_getset[] = {
    {"settled", (getter)core_settled, NULL, "True once the model tracks.", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyTypeObject StreamClockCoreType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "ftbridge._sample_core.StreamClockCore",
    .tp_basicsize = sizeof(StreamClockCore),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_BASETYPE,
    .tp_doc = "StreamClock's model without a counter modulus (see the C source).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)core_init,
    .tp_dealloc = (destructor)core_dealloc,
    .tp_methods = core_methods,
    .tp_getset = core_getset,
};

int add_stream_clock_type(PyObject *module)
{
    PyObject *math = PyImport_ImportModule("math");
    if (math == NULL) {
        return -1;
    }
    math_fsum = PyObject_GetAttrString(math, "fsum");
    Py_DECREF(math);
    if (math_fsum == NULL || PyType_Ready(&StreamClockCoreType) < 0) {
        return -1;
    }
    Py_INCREF(&StreamClockCoreType);
    if (PyModule_AddObject(module, "StreamClockCore", (PyObject *)&StreamClockCoreType) < 0) {
        Py_DECREF(&StreamClockCoreType);
        return -1;
    }
    return 0;
}
