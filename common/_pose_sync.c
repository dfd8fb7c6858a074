/* The compiled twin of the pose synchroniser's buffers and lookup
 * (ftbridge.daemon.runtime.sync: _PoseTrack, and PoseSynchroniser.pose_at with its counters).
 *
 * PoseSyncCore holds both sources' recent poses (each a ring of (t, pose floats or none)),
 * the segment each used last, the counters and the pose served last; it runs push,
 * segment (the cached one, else the search), the segment's constants (_Segment.__init__)
 * and pose_at operation for operation as the reference, so every SyncedPose is the
 * reference's bit for bit. The poses' floats come from the caller (the matrix products stay
 * numpy's, in sync.py). Times are int64 ns (host monotonic): beyond, OverflowError;
 * differences between them are taken exactly (128 bits), as Python's ints are, and an age
 * beyond int64 raises OverflowError (the Python path would give a big integer).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <string.h>

#include "_pose_sync.h"

/* ---- the pose between two samples (sync._Segment) -------------------------------------
 *     u = (t - t0) / (t1 - t0);  q = SLERP(q0, q1; u)  (normalised lerp below 1 urad);
 *     p = p0 + u (p1 - p0);      A = [[R(q), p], [0, 1]] */

typedef struct {
    long long t0_ns;
    double inv_dt;
    int small;
    double theta, inv_sin;
    double w0, x0, y0, z0, w1, x1, y1, z1;
    double p0x, p0y, p0z, dpx, dpy, dpz;
} PoseSegment;

/* The pose ``elapsed`` ns after t0 (a float, as Python's int times a float is): the (4, 4)
 * transform row-major in A, (w, x, y, z) in q. */
static inline void pose_segment_evaluate(const PoseSegment *s, double elapsed, double A[16],
                                         double q[4])
{
    double u = elapsed * s->inv_dt;
    double s0, s1;
    if (s->small) {
        s0 = 1.0 - u;
        s1 = u;
    } else {
        double theta = s->theta;
        s0 = sin((1.0 - u) * theta) * s->inv_sin;
        s1 = sin(u * theta) * s->inv_sin;
    }
    double w = s0 * s->w0 + s1 * s->w1;
    double x = s0 * s->x0 + s1 * s->x1;
    double y = s0 * s->y0 + s1 * s->y1;
    double z = s0 * s->z0 + s1 * s->z1;
    if (s->small) {
        double n = 1.0 / sqrt(w * w + x * x + y * y + z * z);
        w = w * n;
        x = x * n;
        y = y * n;
        z = z * n;
    }
    /* R(q) = [[1 - 2(y^2 + z^2), 2(xy - wz), 2(xz + wy)],
     *         [2(xy + wz), 1 - 2(x^2 + z^2), 2(yz - wx)],
     *         [2(xz - wy), 2(yz + wx), 1 - 2(x^2 + y^2)]] */
    double xx = x * x, yy = y * y, zz = z * z;
    double xy = x * y, xz = x * z, yz = y * z;
    double wx = w * x, wy = w * y, wz = w * z;
    A[0] = 1.0 - 2.0 * (yy + zz);
    A[1] = 2.0 * (xy - wz);
    A[2] = 2.0 * (xz + wy);
    A[3] = s->p0x + u * s->dpx;
    A[4] = 2.0 * (xy + wz);
    A[5] = 1.0 - 2.0 * (xx + zz);
    A[6] = 2.0 * (yz - wx);
    A[7] = s->p0y + u * s->dpy;
    A[8] = 2.0 * (xz - wy);
    A[9] = 2.0 * (yz + wx);
    A[10] = 1.0 - 2.0 * (xx + yy);
    A[11] = s->p0z + u * s->dpz;
    A[12] = A[13] = A[14] = 0.0;
    A[15] = 1.0;
    q[0] = w;
    q[1] = x;
    q[2] = y;
    q[3] = z;
}

typedef struct {
    long long t;
    int has_pose;
    double f[7]; /* w, x, y, z, px, py, pz */
} TrackSample;

typedef struct {
    PoseSegment segment;
    long long t1_ns, lo_ns, hi_ns;
} Span;

typedef struct {
    int enabled;
    TrackSample *ring;
    Py_ssize_t capacity, start, count;
    long long max_gap_ns, max_extrapolation_ns;
    double small_angle_rad; /* below it the normalised blend replaces SLERP */
    int has_span;
    Span span;
    long long out_of_order;
} Track;

enum { SOURCE_NONE, SOURCE_TRACKER, SOURCE_ROBOT };

typedef struct {
    PyObject_HEAD
    Track tracks[2]; /* tracker, robot */
    int source;
    long long served_tracker, served_robot, fallbacks, stale, extrapolated;
    PyObject *frame;       /* str */
    PyObject *pose_type;   /* SyncedPose */
    PyObject *last;        /* the SyncedPose served last */
} PoseSyncCore;

static PyObject *source_names[3]; /* "none", "tracker", "robot" */
static PyObject *rotation_index;  /* (slice(None, 3), slice(None, 3)) */
static PyObject *str_flags, *str_writeable, *numpy_empty, *shape_four_by_four;

/* Python's x ** 2 is libm's pow(x, 2.0), which does not always round as x * x does; the
 * compiler would make a direct pow(x, 2.0) into x * x, so it is called through this. */
static double (*volatile libm_pow)(double, double) = pow;

/* ---- a source's buffer (_PoseTrack) ---------------------------------------------------- */

static TrackSample *sample_at(const Track *track, Py_ssize_t i)
{
    return &track->ring[(track->start + i) % track->capacity];
}

static void push(Track *track, long long t, const double *pose)
{
    if (track->count && t <= sample_at(track, track->count - 1)->t) {
        track->out_of_order += 1;
        return;
    }
    TrackSample *slot;
    if (track->count == track->capacity) { /* deque(maxlen): the oldest goes */
        slot = sample_at(track, 0);
        track->start = (track->start + 1) % track->capacity;
    } else {
        slot = sample_at(track, track->count++);
    }
    slot->t = t;
    slot->has_pose = pose != NULL;
    if (pose != NULL) {
        memcpy(slot->f, pose, sizeof slot->f);
    }
    /* it extrapolated past what is no longer the newest sample */
    if (track->has_span && track->span.hi_ns > track->span.t1_ns) {
        track->has_span = 0;
    }
}

/* _Segment.__init__ between samples i0 and i1: 0, or -1 when one has no pose. */
static int between(const Track *track, Py_ssize_t i0, Py_ssize_t i1, long long lo_ns,
                   long long hi_ns, Span *out)
{
    const TrackSample *a = sample_at(track, i0), *b = sample_at(track, i1);
    if (!a->has_pose || !b->has_pose) {
        return -1;
    }
    PoseSegment *s = &out->segment;
    out->lo_ns = lo_ns;
    out->hi_ns = hi_ns;
    out->t1_ns = b->t;
    s->t0_ns = a->t;
    s->inv_dt = b->t > a->t ? 1.0 / (double)((__int128)b->t - a->t) : 0.0;
    double w0 = a->f[0], x0 = a->f[1], y0 = a->f[2], z0 = a->f[3];
    double w1 = b->f[0], x1 = b->f[1], y1 = b->f[2], z1 = b->f[3];
    /* shorter arc: q_1 -> -q_1 when q_0 . q_1 < 0 */
    if (w0 * w1 + x0 * x1 + y0 * y1 + z0 * z1 < 0.0) {
        w1 = -w1, x1 = -x1, y1 = -y1, z1 = -z1;
    }
    /* theta = 2 atan2(|q_1 - q_0|, |q_1 + q_0|) */
    double dw = w1 - w0, dx = x1 - x0, dy = y1 - y0, dz = z1 - z0;
    double sw = w1 + w0, sx = x1 + x0, sy = y1 + y0, sz = z1 + z0;
    double diff = sqrt(libm_pow(dw, 2.0) + libm_pow(dx, 2.0) + libm_pow(dy, 2.0) +
                       libm_pow(dz, 2.0));
    double total = sqrt(libm_pow(sw, 2.0) + libm_pow(sx, 2.0) + libm_pow(sy, 2.0) +
                        libm_pow(sz, 2.0));
    s->theta = 2.0 * atan2(diff, total);
    s->small = s->theta < track->small_angle_rad;
    s->inv_sin = s->small ? 0.0 : 1.0 / sin(s->theta);
    s->w0 = w0, s->x0 = x0, s->y0 = y0, s->z0 = z0;
    s->w1 = w1, s->x1 = x1, s->y1 = y1, s->z1 = z1;
    s->p0x = a->f[4], s->p0y = a->f[5], s->p0z = a->f[6];
    s->dpx = b->f[4] - a->f[4], s->dpy = b->f[5] - a->f[5], s->dpz = b->f[6] - a->f[6];
    return 0;
}

/* _PoseTrack._find: 0 and *out, or -1 when this source cannot serve t. */
static int find(const Track *track, long long t, Span *out)
{
    Py_ssize_t n = track->count, lo = 0, hi = n;
    while (lo < hi) { /* bisect_right: times[i - 1] <= t < times[i] */
        Py_ssize_t mid = (lo + hi) / 2;
        if (t < sample_at(track, mid)->t) {
            hi = mid;
        } else {
            lo = mid + 1;
        }
    }
    Py_ssize_t i = lo;
    if (i == 0) {
        return -1;
    }
    if (i < n) {
        long long before = sample_at(track, i - 1)->t, after = sample_at(track, i)->t;
        if ((__int128)after - before > track->max_gap_ns) {
            return -1;
        }
        return between(track, i - 1, i, before, after, out);
    }
    long long newest = sample_at(track, n - 1)->t;
    /* beyond int64 the horizon is past every time there is */
    __int128 reach = (__int128)newest + track->max_extrapolation_ns;
    long long horizon = reach > INT64_MAX ? INT64_MAX : (long long)reach;
    if (t > horizon) {
        return -1;
    }
    if (n >= 2 && (__int128)newest - sample_at(track, n - 2)->t <= track->max_gap_ns &&
        between(track, n - 2, n - 1, newest, horizon, out) == 0) {
        return 0;
    }
    return between(track, n - 1, n - 1, newest, horizon, out);
}

/* _PoseTrack.segment: the cached span or a new one covering t (cached), NULL if none. */
static const Span *segment(Track *track, long long t)
{
    if (track->has_span && track->span.lo_ns <= t && t <= track->span.hi_ns) {
        return &track->span;
    }
    Span found;
    if (find(track, t, &found) != 0) {
        return NULL;
    }
    track->span = found;
    track->has_span = 1;
    return &track->span;
}

/* ---- the lookup (PoseSynchroniser.pose_at, _serve) ------------------------------------- */

static PyObject *synced_pose(PoseSyncCore *self, PyObject *items)
{
    PyObject *args = PyTuple_Pack(1, items);
    Py_DECREF(items);
    if (args == NULL) {
        return NULL;
    }
    PyObject *pose = PyTuple_Type.tp_new((PyTypeObject *)self->pose_type, args, NULL);
    Py_DECREF(args);
    return pose;
}

static PyObject *serve(PoseSyncCore *self, const Span *span, long long t, int source)
{
    double A[16], q[4];
    pose_segment_evaluate(&span->segment, (double)((__int128)t - span->segment.t0_ns), A, q);
    int extrapolated = t > span->t1_ns;
    /* age = t - t_newest past the newest sample, 0 between two samples */
    long long age = 0;
    if (extrapolated && __builtin_sub_overflow(t, span->t1_ns, &age)) {
        PyErr_SetString(PyExc_OverflowError, "a pose's age beyond the int64 range of ns");
        return NULL;
    }
    if (extrapolated) {
        self->extrapolated += 1;
    }
    self->source = source;
    PyObject *array = PyObject_CallFunctionObjArgs(numpy_empty, shape_four_by_four, NULL);
    if (array == NULL) {
        return NULL;
    }
    Py_buffer view;
    if (PyObject_GetBuffer(array, &view, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) != 0) {
        Py_DECREF(array);
        return NULL;
    }
    memcpy(view.buf, A, sizeof A);
    PyBuffer_Release(&view);
    PyObject *flags = PyObject_GetAttr(array, str_flags);
    if (flags == NULL || PyObject_SetAttr(flags, str_writeable, Py_False) != 0) {
        Py_XDECREF(flags);
        Py_DECREF(array);
        return NULL;
    }
    Py_DECREF(flags);
    PyObject *rotation = PyObject_GetItem(array, rotation_index);
    if (rotation == NULL) {
        Py_DECREF(array);
        return NULL;
    }
    PyObject *items = Py_BuildValue("(LNN(dddd)OOOOLL)", t, array, rotation, q[0], q[1], q[2],
                                    q[3], source_names[source], self->frame, Py_False,
                                    extrapolated ? Py_True : Py_False, t, age);
    if (items == NULL) {
        return NULL;
    }
    PyObject *pose = synced_pose(self, items);
    if (pose == NULL) {
        return NULL;
    }
    Py_INCREF(pose);
    Py_SETREF(self->last, pose);
    return pose;
}

/* the last pose, stale: last._replace(t_ns=t, source="none", stale=True, extrapolated=False,
 * age_ns=age), age = its own age + the time since it was served for (None if either is) */
static PyObject *stale_pose(PoseSyncCore *self, long long t)
{
    PyObject *last = self->last;
    PyObject *last_age = PyTuple_GET_ITEM(last, 9), *last_time = PyTuple_GET_ITEM(last, 8);
    PyObject *age;
    if (last_age == Py_None || last_time == Py_None) {
        age = Py_NewRef(Py_None);
    } else {
        long long a = PyLong_AsLongLong(last_age), served = PyLong_AsLongLong(last_time);
        if (PyErr_Occurred()) {
            return NULL;
        }
        long long total;
        if (__builtin_add_overflow(a, t, &total) || __builtin_sub_overflow(total, served, &total)) {
            /* a + t - served in 128 bits, as Python's ints, when only the sum overflows */
            __int128 exact = (__int128)a + t - served;
            if (exact > INT64_MAX || exact < INT64_MIN) {
                PyErr_SetString(PyExc_OverflowError, "a pose's age beyond the int64 range of ns");
                return NULL;
            }
            total = (long long)exact;
        }
        age = PyLong_FromLongLong(total);
        if (age == NULL) {
            return NULL;
        }
    }
    PyObject *items = Py_BuildValue("(LOOOOOOOON)", t, PyTuple_GET_ITEM(last, 1),
                                    PyTuple_GET_ITEM(last, 2), PyTuple_GET_ITEM(last, 3),
                                    source_names[SOURCE_NONE], PyTuple_GET_ITEM(last, 5),
                                    Py_True, Py_False, last_time, age);
    return items == NULL ? NULL : synced_pose(self, items);
}

static int check_initialised(const PoseSyncCore *self)
{
    if (self->last == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "PoseSyncCore.__init__ was not called");
        return -1;
    }
    return 0;
}

static PyObject *sync_pose_at(PoseSyncCore *self, PyObject *arg)
{
    if (check_initialised(self) != 0) {
        return NULL;
    }
    long long t = PyLong_AsLongLong(arg);
    if (t == -1 && PyErr_Occurred()) {
        return NULL;
    }
    Track *tracker = &self->tracks[0], *robot = &self->tracks[1];
    if (tracker->enabled) {
        const Span *span = segment(tracker, t);
        if (span != NULL) {
            self->served_tracker += 1;
            return serve(self, span, t, SOURCE_TRACKER);
        }
    }
    if (robot->enabled) {
        const Span *span = segment(robot, t);
        if (span != NULL) {
            if (tracker->enabled && self->source != SOURCE_ROBOT) {
                self->fallbacks += 1;
            }
            self->served_robot += 1;
            return serve(self, span, t, SOURCE_ROBOT);
        }
    }
    self->stale += 1;
    self->source = SOURCE_NONE;
    return stale_pose(self, t);
}

/* ---- the type ------------------------------------------------------------------------ */

static int track_init(Track *track, PyObject *max_gap_ns, Py_ssize_t capacity,
                      long long max_extrapolation_ns, double small_angle_rad)
{
    PyMem_Free(track->ring);
    memset(track, 0, sizeof *track);
    if (max_gap_ns == Py_None) {
        return 0;
    }
    track->max_gap_ns = PyLong_AsLongLong(max_gap_ns);
    if (track->max_gap_ns == -1 && PyErr_Occurred()) {
        return -1;
    }
    track->ring = PyMem_Calloc((size_t)capacity, sizeof(TrackSample));
    if (track->ring == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    track->enabled = 1;
    track->capacity = capacity;
    track->max_extrapolation_ns = max_extrapolation_ns;
    track->small_angle_rad = small_angle_rad;
    return 0;
}

static int sync_init(PoseSyncCore *self, PyObject *args, PyObject *kwargs)
{
    static char *names[] = {"buffer_size",  "tracker_max_gap_ns", "robot_max_gap_ns",
                            "max_extrapolation_ns", "small_angle_rad", "frame",
                            "pose_type", "first", NULL};
    Py_ssize_t capacity;
    long long max_extrapolation_ns;
    double small_angle_rad;
    PyObject *tracker_gap, *robot_gap, *frame, *pose_type, *first;
    if (!PyArg_ParseTupleAndKeywords(args, kwargs, "nOOLdUOO", names, &capacity, &tracker_gap,
                                     &robot_gap, &max_extrapolation_ns, &small_angle_rad, &frame,
                                     &pose_type, &first)) {
        return -1;
    }
    if (capacity < 2 || !PyType_Check(pose_type) ||
        !PyType_IsSubtype((PyTypeObject *)pose_type, &PyTuple_Type) ||
        !PyObject_TypeCheck(first, (PyTypeObject *)pose_type) || PyTuple_GET_SIZE(first) != 10) {
        PyErr_SetString(PyExc_ValueError, "PoseSyncCore: a buffer of >= 2 and a SyncedPose");
        return -1;
    }
    if (track_init(&self->tracks[0], tracker_gap, capacity, max_extrapolation_ns,
                   small_angle_rad) != 0 ||
        track_init(&self->tracks[1], robot_gap, capacity, max_extrapolation_ns,
                   small_angle_rad) != 0) {
        Py_CLEAR(self->last); /* not initialised: every method refuses */
        return -1;
    }
    self->source = SOURCE_NONE;
    self->served_tracker = self->served_robot = self->fallbacks = 0;
    self->stale = self->extrapolated = 0;
    Py_XSETREF(self->frame, Py_NewRef(frame));
    Py_XSETREF(self->pose_type, Py_NewRef(pose_type));
    Py_XSETREF(self->last, Py_NewRef(first));
    return 0;
}

static void sync_dealloc(PoseSyncCore *self)
{
    PyMem_Free(self->tracks[0].ring);
    PyMem_Free(self->tracks[1].ring);
    Py_XDECREF(self->frame);
    Py_XDECREF(self->pose_type);
    Py_XDECREF(self->last);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* push_tracker / push_robot(t_ns, pose): pose the 7 floats of sync._pose_floats, or None */
static PyObject *push_into(Track *track, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "push(t_ns, pose floats or None)");
        return NULL;
    }
    if (!track->enabled) {
        PyErr_SetString(PyExc_ValueError, "this source is not configured");
        return NULL;
    }
    long long t = PyLong_AsLongLong(args[0]);
    if (t == -1 && PyErr_Occurred()) {
        return NULL;
    }
    if (args[1] == Py_None) {
        push(track, t, NULL);
        Py_RETURN_NONE;
    }
    double pose[7];
    if (!PyTuple_Check(args[1]) || PyTuple_GET_SIZE(args[1]) != 7) {
        PyErr_SetString(PyExc_TypeError, "a pose is 7 floats (w, x, y, z, px, py, pz)");
        return NULL;
    }
    for (int i = 0; i < 7; i++) {
        pose[i] = PyFloat_AsDouble(PyTuple_GET_ITEM(args[1], i));
        if (pose[i] == -1.0 && PyErr_Occurred()) {
            return NULL;
        }
    }
    push(track, t, pose);
    Py_RETURN_NONE;
}

static PyObject *sync_push_tracker(PoseSyncCore *self, PyObject *const *args, Py_ssize_t n)
{
    return check_initialised(self) != 0 ? NULL : push_into(&self->tracks[0], args, n);
}

static PyObject *sync_push_robot(PoseSyncCore *self, PyObject *const *args, Py_ssize_t n)
{
    return check_initialised(self) != 0 ? NULL : push_into(&self->tracks[1], args, n);
}

static PyObject *sync_counters(PoseSyncCore *self, PyObject *unused)
{
    if (check_initialised(self) != 0) {
        return NULL;
    }
    /* (served_tracker, served_robot, fallbacks, stale, extrapolated, out_of_order, source) */
    return Py_BuildValue("(LLLLLLO)", self->served_tracker, self->served_robot, self->fallbacks,
                         self->stale, self->extrapolated,
                         self->tracks[0].out_of_order + self->tracks[1].out_of_order,
                         source_names[self->source]);
}

static PyMethodDef sync_methods[] = {
    {"pose_at", (PyCFunction)sync_pose_at, METH_O,
     "The sensor pose at t_ns (PoseSynchroniser.pose_at)."},
    {"push_tracker", (PyCFunction)(void (*)(void))sync_push_tracker, METH_FASTCALL,
     "Buffer a tracker sample's pose floats, or None (_PoseTrack.push)."},
    {"push_robot", (PyCFunction)(void (*)(void))sync_push_robot, METH_FASTCALL,
     "Buffer a robot sample's pose floats (_PoseTrack.push)."},
    {"counters", (PyCFunction)sync_counters, METH_NOARGS,
     "The counters of PoseSynchroniser.counters, as a tuple (see the C source)."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject PoseSyncCoreType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "ftbridge._sample_core.PoseSyncCore",
    .tp_basicsize = sizeof(PoseSyncCore),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The pose synchroniser's buffers and lookup (see the C source).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)sync_init,
    .tp_dealloc = (destructor)sync_dealloc,
    .tp_methods = sync_methods,
};

int add_pose_sync_type(PyObject *module)
{
    const char *names[3] = {"none", "tracker", "robot"};
    for (int i = 0; i < 3; i++) {
        source_names[i] = PyUnicode_InternFromString(names[i]);
        if (source_names[i] == NULL) {
            return -1;
        }
    }
    PyObject *three = PyLong_FromLong(3);
    PyObject *upto3 = three == NULL ? NULL : PySlice_New(NULL, three, NULL);
    Py_XDECREF(three);
    if (upto3 == NULL) {
        return -1;
    }
    rotation_index = PyTuple_Pack(2, upto3, upto3);
    Py_DECREF(upto3);
    PyObject *numpy = PyImport_ImportModule("numpy");
    if (numpy == NULL) {
        return -1;
    }
    numpy_empty = PyObject_GetAttrString(numpy, "empty");
    Py_DECREF(numpy);
    str_flags = PyUnicode_InternFromString("flags");
    str_writeable = PyUnicode_InternFromString("writeable");
    shape_four_by_four = Py_BuildValue("(ii)", 4, 4);
    if (rotation_index == NULL || numpy_empty == NULL || str_flags == NULL ||
        str_writeable == NULL || shape_four_by_four == NULL || PyType_Ready(&PoseSyncCoreType) < 0) {
        return -1;
    }
    Py_INCREF(&PoseSyncCoreType);
    if (PyModule_AddObject(module, "PoseSyncCore", (PyObject *)&PoseSyncCoreType) < 0) {
        Py_DECREF(&PoseSyncCoreType);
        return -1;
    }
    return 0;
}
