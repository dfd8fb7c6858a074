/* FtStep: Pipeline._process on its common configuration, in one call per F/T sample.
 *
 * Reference: ftbridge.daemon.runtime.pipeline.Pipeline._process, which stays the
 * behaviour. The pipeline builds an FtStep (Pipeline._compiled_step) when the sample's
 * whole path is what this file covers: calibrated, with a pose synchroniser; no recorder,
 * no history for the identify service; no effect or inertial compensation; no per-sample
 * bound; a sink that takes the compiled encoder's bytes. Its call step(pipeline, stamped)
 * does what _process does, statement for statement and in the same order: the same
 * objects' methods are called (the clock model, the synchroniser's lookup, the filters'
 * compiled step, the compensator's, the encoder, the sink, the control outputs) and the
 * same attributes of the pipeline, its counters and its filters are read and written, so
 * the state stays where the Python path keeps it and either path may process the next
 * sample. What it saves is the interpreter between those calls (tests/test_ft_step.py runs
 * both on the same streams and compares every output, counter and state). The sample
 * numbers it adds to stay within int64 (beyond it OverflowError, raised before anything
 * changed, where the Python path would go on with big integers; no count comes near). An
 * FtStep is initialised once: a second __init__ is refused, as a call with the object
 * half-built would crash.
 *
 * step returns True when it processed the sample, False (nothing changed) for a sample
 * without a device clock: the Python path then processes it. Wherever a called twin
 * declines (a filter step over lost samples, a value the encoder does not take), the
 * Python method the reference calls there runs, and whatever it raises propagates as from
 * _process. */
#include "_ft_step.h"

#include <math.h>

enum { BIT_STALE, BIT_EXTRAPOLATED, BIT_SATURATED, BIT_FAULT, BIT_SETTLING, BIT_GAP,
       BIT_TIME_UNCERTAIN, N_BITS };
enum { TOPIC_RAW, TOPIC_FILTERED, TOPIC_COMPENSATED, TOPIC_POSE, N_TOPICS };
enum { SOURCE_NONE, SOURCE_TRACKER, SOURCE_ROBOT, N_SOURCES };
/* SyncedPose's fields, by position */
enum { POSE_R_P_S = 2, POSE_SOURCE = 4, POSE_STALE = 6, POSE_EXTRAPOLATED = 7,
       POSE_AGE_NS = 9, POSE_FIELDS = 10 };

/* One WrenchKalmanFilter: its fixed lists and constants, and its own step. */
typedef struct {
    PyObject *filter, *x0, *x1, *K0, *K1, *dt, *period_ns;
    PyObject *core_step; /* the filter's compiled step, or None */
    PyObject *step;      /* filter.step */
} Filter;

typedef struct {
    PyObject_HEAD
    PyObject *clock, *clock_update;
    PyObject *pose_at;
    Filter raw, ext;
    PyObject *period_tolerance;
    PyObject *compensator, *constants, *core_compensate, *compensate;
    PyObject *encode, *sink, *put_protobuf, *message_type;
    PyObject *puts; /* sink.publisher_puts (a dict, topic -> put), or NULL: none */
    PyObject *publish, *publish_pose, *restart_motion; /* Pipeline's functions, unbound */
    PyObject *wants, *control, *control_publish;
    PyObject *control_topics; /* ControlOutputs.TOPICS: what control.publish may publish */
    PyObject *flag_sets, *pose_sources;
    PyObject *sources[N_SOURCES];
    PyObject *topics[N_TOPICS];
    long bits[N_BITS];
    PyObject *settle, *pose_offset_ns, *decimation, *tool;
    long long settle_value;
    int initialised;
} FtStep;

static PyObject *s_host_ns, *s_sequence, *s_device_time_ns, *s_payload, *s_wrench, *s_healthy,
    *s_saturated, *s_settled, *s_update, *s_step, *s_initialised, *s_last_t_ns, *s_x0, *s_x1,
    *s_K0, *s_K1, *s_dt, *s_period_ns, *s_core_step, *s_constants, *s_core_compensate,
    *s_compensate, *s_utc_offset_ns, *s_last_raw, *s_sensor_seq, *s_seq, *s_last_ft_device_ns,
    *s_ft_period_ns, *s_last_pose, *s_motion_source, *s_robot_clock_settled,
    *s_tracker_clock_settled, *s_held, *s_held_since_ns, *s_ext_suspect_until,
    *s_last_compensated, *s_processed, *s_sensor_fault, *s_input_gaps, *s_stale_pose,
    *s_robot_pose, *s_time_uncertain, *s_no_pose_yet, *s_published, *s_sensor, *s_empty, *s_blank, *s_counters,
    *s_put_protobuf, *s_publisher_puts, *s_publish_errors, *s_publish, *s_TOPICS,
    *s_last_external, *s_origin, *py_zero, *py_one,
    *py_two, *py_three;

/* ---- small helpers (each: 0, or -1 with an exception set) ---------------------------- */

/* counters.<name> += 1 */
static int bump(PyObject *counters, PyObject *name)
{
    PyObject *value = PyObject_GetAttr(counters, name);
    if (value == NULL) {
        return -1;
    }
    PyObject *more = PyNumber_Add(value, py_one);
    Py_DECREF(value);
    if (more == NULL) {
        return -1;
    }
    int failed = PyObject_SetAttr(counters, name, more);
    Py_DECREF(more);
    return failed;
}

/* *out = a + b, or -1 with OverflowError beyond int64. */
static int checked_add(long long a, long long b, long long *out)
{
    if (__builtin_add_overflow(a, b, out)) {
        PyErr_SetString(PyExc_OverflowError, "FtStep: a sample count beyond int64");
        return -1;
    }
    return 0;
}

/* The truth of obj.<name>: 1, 0, or -1. */
static int attribute_true(PyObject *obj, PyObject *name)
{
    PyObject *value = PyObject_GetAttr(obj, name);
    if (value == NULL) {
        return -1;
    }
    int truth = PyObject_IsTrue(value);
    Py_DECREF(value);
    return truth;
}

/* obj.<name> as a C long long (the pipeline's own counts and sample numbers). */
static int attribute_long(PyObject *obj, PyObject *name, long long *out)
{
    PyObject *value = PyObject_GetAttr(obj, name);
    if (value == NULL) {
        return -1;
    }
    *out = PyLong_AsLongLong(value);
    Py_DECREF(value);
    return *out == -1 && PyErr_Occurred() ? -1 : 0;
}

static int set_long(PyObject *obj, PyObject *name, long long value)
{
    PyObject *number = PyLong_FromLongLong(value);
    if (number == NULL) {
        return -1;
    }
    int failed = PyObject_SetAttr(obj, name, number);
    Py_DECREF(number);
    return failed;
}

/* The truth of a comparison of two Python ints: 1, 0, or -1. */
static int compare(PyObject *a, PyObject *b, int op) { return PyObject_RichCompareBool(a, b, op); }

/* _FLAG_SETS[bits]: a new reference. */
static PyObject *flag_set(const FtStep *self, long bits)
{
    PyObject *key = PyLong_FromLong(bits);
    if (key == NULL) {
        return NULL;
    }
    PyObject *flags = PyObject_GetItem(self->flag_sets, key);
    Py_DECREF(key);
    return flags;
}

/* WrenchKalmanFilter.step(z, t_ns): its compiled step when it has one and is initialised,
 * else (or when that declines) its own step. A new reference. */
static PyObject *filter_step(const Filter *f, PyObject *tolerance, PyObject *z, PyObject *t_ns)
{
    if (f->core_step != Py_None) {
        int initialised = attribute_true(f->filter, s_initialised);
        if (initialised < 0) {
            return NULL;
        }
        if (initialised) {
            PyObject *last = PyObject_GetAttr(f->filter, s_last_t_ns);
            if (last == NULL) {
                return NULL;
            }
            PyObject *args[10] = {f->x0, f->x1, f->K0, f->K1, f->dt, f->period_ns,
                                  tolerance, z, t_ns, last};
            PyObject *out = PyObject_Vectorcall(f->core_step, args, 10, NULL);
            Py_DECREF(last);
            if (out == NULL) {
                return NULL;
            }
            if (out != Py_None) {
                if (PyObject_SetAttr(f->filter, s_last_t_ns, t_ns) != 0) {
                    Py_DECREF(out);
                    return NULL;
                }
                return out;
            }
            Py_DECREF(out);
        }
    }
    PyObject *args[2] = {z, t_ns};
    return PyObject_Vectorcall(f->step, args, 2, NULL);
}

/* GravityCompensator.compensate(wrench, R_P_S): a new reference. */
static PyObject *compensate(const FtStep *self, PyObject *wrench, PyObject *R)
{
    if (self->core_compensate != Py_None) {
        PyObject *args[3] = {self->constants, wrench, R};
        PyObject *out = PyObject_Vectorcall(self->core_compensate, args, 3, NULL);
        if (out == NULL || out != Py_None) {
            return out;
        }
        Py_DECREF(out);
    }
    PyObject *args[2] = {wrench, R};
    return PyObject_Vectorcall(self->compensate, args, 2, NULL);
}

/* Whether a subscriber wants topic k (sink.wants): 1, 0, or -1. */
static int wanted(const FtStep *self, int k)
{
    PyObject *answer = PyObject_CallOneArg(self->wants, self->topics[k]);
    if (answer == NULL) {
        return -1;
    }
    int truth = PyObject_IsTrue(answer);
    Py_DECREF(answer);
    return truth;
}

/* ControlOutputs.wanted: whether the sink wants any of control.TOPICS, asked in their order
 * up to the first yes. When it wants none, control.publish would only hold the external
 * wrench, which the caller then does itself (as _process). */
static int control_wanted(const FtStep *self)
{
    PyObject *topics = self->control_topics;
    for (Py_ssize_t i = 0; i < PyTuple_GET_SIZE(topics); i++) {
        PyObject *answer = PyObject_CallOneArg(self->wants, PyTuple_GET_ITEM(topics, i));
        if (answer == NULL) {
            return -1;
        }
        int truth = PyObject_IsTrue(answer);
        Py_DECREF(answer);
        if (truth != 0) {
            return truth;
        }
    }
    return 0;
}

/* sink.put_protobuf(topic k, WrenchSample, data), or, once the sink has declared the topic's
 * publisher, that publisher's own put (sink.publisher_puts): the put put_protobuf makes, a put
 * that raises counted in sink.publish_errors as put_protobuf counts it. put_protobuf would
 * also ask again whether a subscriber matches; the caller asked just before (wanted), and in
 * between only the compiled encoder ran, so the answer can only have changed on zenoh's
 * thread, as it can between put_protobuf's own question and its put: one sample more or
 * less around a subscriber's arrival or departure, on either path. */
static int put_bytes(const FtStep *self, int k, PyObject *data)
{
    PyObject *out;
    PyObject *put =
        self->puts == NULL ? NULL : PyDict_GetItemWithError(self->puts, self->topics[k]);
    if (put != NULL) {
        Py_INCREF(put); /* borrowed from a dict the put may change */
        out = PyObject_CallOneArg(put, data);
        Py_DECREF(put);
        if (out == NULL) {
            if (!PyErr_ExceptionMatches(PyExc_Exception)) {
                return -1;
            }
            PyErr_Clear(); /* the reference's except Exception */
            return bump(self->sink, s_publish_errors);
        }
    } else {
        if (PyErr_Occurred()) {
            return -1;
        }
        PyObject *put_args[3] = {self->topics[k], self->message_type, data};
        out = PyObject_Vectorcall(self->put_protobuf, put_args, 3, NULL);
        if (out == NULL) {
            return -1;
        }
    }
    Py_DECREF(out);
    return 0;
}

/* Pipeline._publish(topic, seq, t_ns, utc_ns, wrench, source, flags, age, None, tool) on
 * the encoder's path: its bytes to the sink, or (the encoder declined) the reference. */
static int publish(const FtStep *self, PyObject *pipeline, int k, PyObject *seq, PyObject *t_ns,
                   PyObject *utc_ns, PyObject *wrench, PyObject *source, PyObject *flags,
                   PyObject *sensor_seq, PyObject *age, PyObject *tool)
{
    PyObject *encode_args[12] = {seq,   t_ns,       utc_ns, s_sensor, wrench,  source,
                                 flags, sensor_seq, age,    s_empty,  s_empty, tool};
    PyObject *data = PyObject_Vectorcall(self->encode, encode_args, 12, NULL);
    if (data == NULL) {
        return -1;
    }
    if (data != Py_None) {
        int failed = put_bytes(self, k, data);
        Py_DECREF(data);
        return failed;
    }
    Py_DECREF(data);
    PyObject *args[11] = {pipeline, self->topics[k], seq,  t_ns,    utc_ns, wrench,
                          source,   flags,           age,  Py_None, tool};
    PyObject *out = PyObject_Vectorcall(self->publish, args, 11, NULL);
    if (out == NULL) {
        return -1;
    }
    Py_DECREF(out);
    return 0;
}

/* R_P_S[0, 0] is not NaN: the pose has been served (1, 0, or -1). */
static int pose_served(PyObject *R)
{
    PyObject *first = PyObject_GetItem(R, s_origin);
    if (first == NULL) {
        return -1;
    }
    double value = PyFloat_AsDouble(first);
    Py_DECREF(first);
    if (value == -1.0 && PyErr_Occurred()) {
        return -1;
    }
    return !isnan(value);
}

/* ---- the step ------------------------------------------------------------------------ */

/* The compensated branch of _process once the pose has been served (sample seq). */
static int compensate_served(FtStep *self, PyObject *pipeline, long long seq, long *bits,
                             PyObject *device, PyObject *raw, PyObject *R, int stale,
                             PyObject **external, PyObject **compensated)
{
    int held_estimate = 0;
    if (stale) {
        held_estimate = attribute_true(self->ext.filter, s_initialised);
        if (held_estimate < 0) {
            return -1;
        }
    }
    long long held;
    if (attribute_long(pipeline, s_held, &held) != 0) {
        return -1;
    }
    if (held_estimate) {
        /* the pose is not this sample's: the last estimate is held */
        *compensated = PyObject_GetAttr(pipeline, s_last_compensated);
        if (*compensated == NULL) {
            return -1;
        }
        long long more;
        if (checked_add(held, 1, &more) != 0 ||
            (!held && PyObject_SetAttr(pipeline, s_held_since_ns, device) != 0)) {
            return -1;
        }
        return set_long(pipeline, s_held, more);
    }
    /* seq + settle fits: checked when the sample's number was read */
    if (*bits & (self->bits[BIT_STALE] | self->bits[BIT_TIME_UNCERTAIN]) &&
        set_long(pipeline, s_ext_suspect_until, seq + self->settle_value) != 0) {
        return -1;
    }
    if (held) {
        /* recovery = min(settle, ceil((device - held_since) / period)) when both are known
         * and the device clock moved on; Python's ints throughout, as the reference */
        long long recovery = self->settle_value;
        PyObject *since = PyObject_GetAttr(pipeline, s_held_since_ns);
        PyObject *period = since == NULL ? NULL : PyObject_GetAttr(pipeline, s_ft_period_ns);
        if (period == NULL) {
            Py_XDECREF(since);
            return -1;
        }
        int usable = since != Py_None ? PyObject_IsTrue(period) : 0;
        if (usable > 0) {
            usable = compare(device, since, Py_GT);
        }
        if (usable > 0) {
            PyObject *step = PyNumber_Subtract(since, device); /* -(device - since) */
            PyObject *floor = step == NULL ? NULL : PyNumber_FloorDivide(step, period);
            Py_XDECREF(step);
            PyObject *periods = floor == NULL ? NULL : PyNumber_Negative(floor);
            Py_XDECREF(floor);
            if (periods == NULL) {
                usable = -1;
            } else {
                int overflow = 0;
                long long count = PyLong_AsLongLongAndOverflow(periods, &overflow);
                Py_DECREF(periods);
                if (count == -1 && PyErr_Occurred()) {
                    usable = -1;
                } else if (!overflow && count < recovery) {
                    recovery = count;
                }
            }
        }
        Py_DECREF(since);
        Py_DECREF(period);
        if (usable < 0) {
            return -1;
        }
        long long suspect;
        if (attribute_long(pipeline, s_ext_suspect_until, &suspect) != 0) {
            return -1;
        }
        /* recovery <= settle: seq + recovery fits */
        long long until = seq + recovery > suspect ? seq + recovery : suspect;
        if (set_long(pipeline, s_ext_suspect_until, until) != 0 ||
            set_long(pipeline, s_held, 0) != 0) {
            return -1;
        }
    }
    *external = compensate(self, raw, R);
    if (*external == NULL) {
        return -1;
    }
    *compensated = filter_step(&self->ext, self->period_tolerance, *external, device);
    if (*compensated == NULL) {
        return -1;
    }
    return PyObject_SetAttr(pipeline, s_last_compensated, *compensated);
}

static PyObject *step_call(FtStep *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "step(pipeline, stamped)");
        return NULL;
    }
    if (!self->initialised) {
        PyErr_SetString(PyExc_RuntimeError, "FtStep.__init__ was not called");
        return NULL;
    }
    PyObject *pipeline = args[0], *stamped = args[1];
    PyObject *device = PyObject_GetAttr(stamped, s_device_time_ns);
    if (device == NULL) {
        return NULL;
    }
    if (device == Py_None) {
        Py_DECREF(device);
        Py_RETURN_FALSE;
    }
    PyObject *result = NULL;
    PyObject *host = NULL, *sensor_seq = NULL, *payload = NULL, *t_ns = NULL, *offset = NULL,
             *utc_ns = NULL, *raw = NULL, *seq_obj = NULL, *last = NULL, *period = NULL,
             *step = NULL, *filtered = NULL, *pose_t = NULL, *pose = NULL, *motion = NULL,
             *own = NULL, *external = NULL, *compensated = NULL, *frozen = NULL, *out = NULL,
             *counters = NULL, *source = NULL;
    long long seq, next_seq, settle_end;
    long bits = 0;
    int truth;

    /* the sample's number first: one beyond int64 is refused before anything changed */
    if ((host = PyObject_GetAttr(stamped, s_host_ns)) == NULL ||
        (counters = PyObject_GetAttr(pipeline, s_counters)) == NULL ||
        (seq_obj = PyObject_GetAttr(pipeline, s_seq)) == NULL) {
        goto done;
    }
    seq = PyLong_AsLongLong(seq_obj);
    /* seq + settle: the latest sample a flag of this one may reach (the sums below) */
    if ((seq == -1 && PyErr_Occurred()) || checked_add(seq, 1, &next_seq) != 0 ||
        checked_add(seq, self->settle_value, &settle_end) != 0) {
        goto done;
    }
    /* t_ns = clock.update(device, host_ns); utc_ns = t_ns + utc offset */
    PyObject *update_args[2] = {device, host};
    t_ns = PyObject_Vectorcall(self->clock_update, update_args, 2, NULL);
    if (t_ns == NULL || (offset = PyObject_GetAttr(pipeline, s_utc_offset_ns)) == NULL ||
        (utc_ns = PyNumber_Add(t_ns, offset)) == NULL ||
        (payload = PyObject_GetAttr(stamped, s_payload)) == NULL ||
        (raw = PyObject_GetAttr(payload, s_wrench)) == NULL ||
        PyObject_SetAttr(pipeline, s_last_raw, raw) != 0 ||
        (sensor_seq = PyObject_GetAttr(stamped, s_sequence)) == NULL ||
        PyObject_SetAttr(pipeline, s_sensor_seq, sensor_seq) != 0 ||
        set_long(pipeline, s_seq, next_seq) != 0 || bump(counters, s_processed) != 0) {
        goto done;
    }

    if ((truth = attribute_true(payload, s_healthy)) < 0) {
        goto done;
    }
    if (!truth) { /* a non-zero status word */
        bits = self->bits[BIT_FAULT];
        if (bump(counters, s_sensor_fault) != 0) {
            goto done;
        }
    }
    if ((truth = attribute_true(payload, s_saturated)) < 0) {
        goto done;
    }
    if (truth) {
        bits |= self->bits[BIT_SATURATED];
        if (bump(counters, s_saturated) != 0) {
            goto done;
        }
    }
    /* samples lost before this one: a step of the device clock beyond 1.5 of its shortest
     * step seen (2 step > 3 period); a step back starts the estimate again */
    if ((last = PyObject_GetAttr(pipeline, s_last_ft_device_ns)) == NULL ||
        (period = PyObject_GetAttr(pipeline, s_ft_period_ns)) == NULL ||
        PyObject_SetAttr(pipeline, s_last_ft_device_ns, device) != 0) {
        goto done;
    }
    if (last != Py_None) {
        if ((step = PyNumber_Subtract(device, last)) == NULL ||
            (truth = compare(step, py_zero, Py_LE)) < 0) {
            goto done;
        }
        if (truth) {
            if (PyObject_SetAttr(pipeline, s_ft_period_ns, Py_None) != 0) {
                goto done;
            }
        } else if (period == Py_None) {
            if (PyObject_SetAttr(pipeline, s_ft_period_ns, step) != 0) {
                goto done;
            }
        } else {
            if ((truth = compare(step, period, Py_LT)) < 0 ||
                (truth && PyObject_SetAttr(pipeline, s_ft_period_ns, step) != 0)) {
                goto done;
            }
            PyObject *twice = PyNumber_Multiply(py_two, step);
            PyObject *thrice = twice == NULL ? NULL : PyNumber_Multiply(py_three, period);
            truth = thrice == NULL ? -1 : compare(twice, thrice, Py_GT);
            Py_XDECREF(twice);
            Py_XDECREF(thrice);
            if (truth < 0 || (truth && bump(counters, s_input_gaps) != 0)) {
                goto done;
            }
            if (truth) {
                bits |= self->bits[BIT_GAP];
            }
        }
    }
    int ft_time_uncertain = attribute_true(self->clock, s_settled);
    if (ft_time_uncertain < 0) {
        goto done;
    }
    ft_time_uncertain = !ft_time_uncertain;
    if (seq < self->settle_value) {
        bits |= self->bits[BIT_SETTLING];
    }
    if (ft_time_uncertain) {
        bits |= self->bits[BIT_TIME_UNCERTAIN];
    }
    filtered = filter_step(&self->raw, self->period_tolerance, raw, device);
    if (filtered == NULL) {
        goto done;
    }

    /* pose = sync.pose_at(t_ns + the calibration's time offset) */
    if ((pose_t = PyNumber_Add(t_ns, self->pose_offset_ns)) == NULL ||
        (pose = PyObject_CallOneArg(self->pose_at, pose_t)) == NULL) {
        goto done;
    }
    if (!PyTuple_Check(pose) || PyTuple_GET_SIZE(pose) != POSE_FIELDS) {
        PyErr_SetString(PyExc_TypeError, "pose_at returned no SyncedPose");
        goto done;
    }
    if (PyObject_SetAttr(pipeline, s_last_pose, pose) != 0) {
        goto done;
    }
    source = PyDict_GetItemWithError(self->pose_sources, PyTuple_GET_ITEM(pose, POSE_SOURCE));
    if (source == NULL) {
        if (!PyErr_Occurred()) { /* KeyError(name), as the dict's own lookup raises it */
            PyObject *key = PyTuple_Pack(1, PyTuple_GET_ITEM(pose, POSE_SOURCE));
            if (key != NULL) {
                PyErr_SetObject(PyExc_KeyError, key);
                Py_DECREF(key);
            }
        }
        goto done;
    }
    Py_INCREF(source); /* held across the calls into Python below */
    if ((motion = PyObject_GetAttr(pipeline, s_motion_source)) == NULL) {
        goto done;
    }
    if (source != self->sources[SOURCE_NONE] && source != motion) {
        /* one fit over two sources' poses would take their disagreement for motion */
        if (motion != self->sources[SOURCE_NONE]) {
            PyObject *restarted = PyObject_CallOneArg(self->restart_motion, pipeline);
            if (restarted == NULL) {
                goto done;
            }
            Py_DECREF(restarted);
        }
        if (PyObject_SetAttr(pipeline, s_motion_source, source) != 0) {
            goto done;
        }
    }
    int stale = PyObject_IsTrue(PyTuple_GET_ITEM(pose, POSE_STALE));
    if (stale < 0) {
        goto done;
    }
    if (stale) {
        bits |= self->bits[BIT_STALE];
        if (bump(counters, s_stale_pose) != 0) {
            goto done;
        }
    }
    if ((truth = PyObject_IsTrue(PyTuple_GET_ITEM(pose, POSE_EXTRAPOLATED))) < 0) {
        goto done;
    }
    if (truth) {
        bits |= self->bits[BIT_EXTRAPOLATED];
    }
    if (source == self->sources[SOURCE_ROBOT]) {
        if (bump(counters, s_robot_pose) != 0 ||
            (truth = attribute_true(pipeline, s_robot_clock_settled)) < 0) {
            goto done;
        }
        if (!truth) {
            bits |= self->bits[BIT_TIME_UNCERTAIN];
        }
    } else if (source == self->sources[SOURCE_TRACKER]) {
        if ((truth = attribute_true(pipeline, s_tracker_clock_settled)) < 0) {
            goto done;
        }
        if (!truth) {
            bits |= self->bits[BIT_TIME_UNCERTAIN];
        }
    }
    if (bits & self->bits[BIT_TIME_UNCERTAIN] && bump(counters, s_time_uncertain) != 0) {
        goto done;
    }
    PyObject *age = PyTuple_GET_ITEM(pose, POSE_AGE_NS);
    /* raw and filtered do not use the pose: only the F/T clock's uncertainty is theirs */
    own = flag_set(self, ft_time_uncertain ? bits : bits & ~self->bits[BIT_TIME_UNCERTAIN]);
    if (own == NULL || (truth = wanted(self, TOPIC_RAW)) < 0 ||
        (truth && publish(self, pipeline, TOPIC_RAW, seq_obj, t_ns, utc_ns, raw, source, own,
                          sensor_seq, age, s_blank) != 0) ||
        (truth = wanted(self, TOPIC_FILTERED)) < 0 ||
        (truth && publish(self, pipeline, TOPIC_FILTERED, seq_obj, t_ns, utc_ns, filtered,
                          source, own, sensor_seq, age, s_blank) != 0)) {
        goto done;
    }

    PyObject *R = PyTuple_GET_ITEM(pose, POSE_R_P_S);
    int served = pose_served(R);
    if (served < 0) {
        goto done;
    }
    if (!served) {
        if (bump(counters, s_no_pose_yet) != 0) {
            goto done;
        }
    } else {
        if (compensate_served(self, pipeline, seq, &bits, device, raw, R, stale, &external,
                              &compensated) != 0) {
            goto done;
        }
        long long suspect;
        if (attribute_long(pipeline, s_ext_suspect_until, &suspect) != 0) {
            goto done;
        }
        if (seq <= suspect) {
            bits |= self->bits[BIT_SETTLING];
        }
        if ((frozen = flag_set(self, bits)) == NULL || (truth = wanted(self, TOPIC_COMPENSATED)) < 0 ||
            (truth && publish(self, pipeline, TOPIC_COMPENSATED, seq_obj, t_ns, utc_ns, compensated,
                              source, frozen, sensor_seq, age, self->tool) != 0)) {
            goto done;
        }
        if ((truth = control_wanted(self)) < 0) {
            goto done;
        }
        if (truth) {
            PyObject *control_args[11] = {seq_obj, t_ns,  utc_ns, sensor_seq,
                                          pose,    source, frozen, age,
                                          external == NULL ? Py_None : external,
                                          compensated, Py_None};
            out = PyObject_Vectorcall(self->control_publish, control_args, 11, NULL);
        } else { /* what control.publish does then: hold the external wrench, if any */
            out = external == NULL || PyObject_SetAttr(self->control, s_last_external,
                                                       external) == 0
                      ? Py_NewRef(Py_None)
                      : NULL;
        }
        if (out == NULL || bump(counters, s_published) != 0) {
            goto done;
        }
    }
    if (served) {
        PyObject *remainder = PyNumber_Remainder(seq_obj, self->decimation);
        truth = remainder == NULL ? -1 : compare(remainder, py_zero, Py_EQ);
        Py_XDECREF(remainder);
        if (truth < 0 || (truth && (truth = wanted(self, TOPIC_POSE)) < 0)) {
            goto done;
        }
        if (truth) {
            PyObject *bits_obj = PyLong_FromLong(bits);
            if (bits_obj == NULL) {
                goto done;
            }
            PyObject *pose_args[7] = {pipeline, seq_obj, t_ns, utc_ns, pose, source, bits_obj};
            PyObject *sent = PyObject_Vectorcall(self->publish_pose, pose_args, 7, NULL);
            Py_DECREF(bits_obj);
            if (sent == NULL) {
                goto done;
            }
            Py_DECREF(sent);
        }
    }
    result = Py_True;
    Py_INCREF(result);
done:
    Py_DECREF(device);
    Py_XDECREF(host);
    Py_XDECREF(sensor_seq);
    Py_XDECREF(payload);
    Py_XDECREF(t_ns);
    Py_XDECREF(offset);
    Py_XDECREF(utc_ns);
    Py_XDECREF(raw);
    Py_XDECREF(seq_obj);
    Py_XDECREF(last);
    Py_XDECREF(period);
    Py_XDECREF(step);
    Py_XDECREF(filtered);
    Py_XDECREF(pose_t);
    Py_XDECREF(pose);
    Py_XDECREF(motion);
    Py_XDECREF(own);
    Py_XDECREF(external);
    Py_XDECREF(compensated);
    Py_XDECREF(frozen);
    Py_XDECREF(out);
    Py_XDECREF(counters);
    Py_XDECREF(source);
    return result;
}

/* ---- the type ------------------------------------------------------------------------ */

#define EACH_OBJECT(X)                                                                     \
    X(clock) X(clock_update) X(pose_at) X(raw.filter) X(raw.x0) X(raw.x1)      \
    X(raw.K0) X(raw.K1) X(raw.dt) X(raw.period_ns) X(raw.core_step) X(raw.step)            \
    X(ext.filter) X(ext.x0) X(ext.x1) X(ext.K0) X(ext.K1) X(ext.dt) X(ext.period_ns)       \
    X(ext.core_step) X(ext.step) X(period_tolerance) X(compensator) X(constants)           \
    X(core_compensate) X(compensate) X(encode) X(sink) X(put_protobuf) X(puts)            \
    X(message_type) X(publish)                                                             \
    X(publish_pose) X(restart_motion) X(wants) X(control) X(control_publish)              \
    X(control_topics) X(flag_sets) X(pose_sources) X(sources[0]) X(sources[1]) X(sources[2]) X(topics[0]) X(topics[1])    \
    X(topics[2]) X(topics[3]) X(settle) X(pose_offset_ns) X(decimation) X(tool)

static int step_traverse(FtStep *self, visitproc visit, void *arg)
{
#define VISIT(field) Py_VISIT(self->field);
    EACH_OBJECT(VISIT)
#undef VISIT
    return 0;
}

static int step_clear(FtStep *self)
{
#define CLEAR(field) Py_CLEAR(self->field);
    EACH_OBJECT(CLEAR)
#undef CLEAR
    self->initialised = 0;
    return 0;
}

static void step_dealloc(FtStep *self)
{
    PyObject_GC_UnTrack(self);
    step_clear(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* A new reference to obj.<name>, stored in *out (NULL and an exception on failure). */
static int take(PyObject *obj, PyObject *name, PyObject **out)
{
    *out = PyObject_GetAttr(obj, name);
    return *out == NULL ? -1 : 0;
}

/* self->puts: sink.publisher_puts if it is a dict, else NULL (the sink has none). */
static int take_puts(FtStep *self, PyObject *sink)
{
    PyObject *puts = PyObject_GetAttr(sink, s_publisher_puts);
    if (puts == NULL) {
        if (!PyErr_ExceptionMatches(PyExc_AttributeError)) {
            return -1;
        }
        PyErr_Clear();
        return 0;
    }
    if (!PyDict_Check(puts)) {
        Py_DECREF(puts);
        PyErr_SetString(PyExc_TypeError, "FtStep: the sink's publisher_puts must be a dict");
        return -1;
    }
    self->puts = puts;
    return 0;
}

static int filter_init(Filter *f, PyObject *filter)
{
    Py_INCREF(filter);
    f->filter = filter;
    return take(filter, s_x0, &f->x0) || take(filter, s_x1, &f->x1) ||
           take(filter, s_K0, &f->K0) || take(filter, s_K1, &f->K1) ||
           take(filter, s_dt, &f->dt) || take(filter, s_period_ns, &f->period_ns) ||
           take(filter, s_core_step, &f->core_step) || take(filter, s_step, &f->step);
}

/* A tuple of exactly n items, each stored (new references); -1 with TypeError otherwise. */
static int unpack(PyObject *tuple, PyObject **items, Py_ssize_t n, const char *what)
{
    if (!PyTuple_Check(tuple) || PyTuple_GET_SIZE(tuple) != n) {
        PyErr_Format(PyExc_TypeError, "%s: a tuple of %zd", what, n);
        return -1;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        items[i] = Py_NewRef(PyTuple_GET_ITEM(tuple, i));
    }
    return 0;
}

/* control.TOPICS, stored: a tuple of strings (its items are read unchecked per sample). */
static int take_control_topics(FtStep *self, PyObject *control)
{
    if (take(control, s_TOPICS, &self->control_topics) != 0) {
        return -1;
    }
    PyObject *topics = self->control_topics;
    int bad = !PyTuple_Check(topics);
    for (Py_ssize_t i = 0; !bad && i < PyTuple_GET_SIZE(topics); i++) {
        bad = !PyUnicode_Check(PyTuple_GET_ITEM(topics, i));
    }
    if (bad) {
        PyErr_SetString(PyExc_TypeError, "FtStep: control.TOPICS must be a tuple of str");
        return -1;
    }
    return 0;
}

/* FtStep(clock, pose_at, raw_filter, ext_filter, period_tolerance, compensator,
 *        encode, sink, message_type, publish, publish_pose, restart_motion, wants,
 *        control, flag_sets, pose_sources, sources, bits, topics, settle,
 *        pose_offset_ns, decimation, tool)
 * sources: (NONE, TRACKER, ROBOT); bits: the flag bits (STALE, EXTRAPOLATED, SATURATED,
 * FAULT, SETTLING, GAP, TIME_UNCERTAIN); topics: (raw, filtered, compensated, pose); sink: its
 * put_protobuf, and its publisher_puts where it has them. */
static int step_init(FtStep *self, PyObject *args, PyObject *kwargs)
{
    PyObject *clock, *pose_at, *raw_filter, *ext_filter, *tolerance, *compensator,
        *encode, *sink, *message_type, *publish_fn, *publish_pose, *restart_motion,
        *wants, *control, *flag_sets, *pose_sources, *sources, *bits, *topics, *settle,
        *pose_offset_ns, *decimation, *tool;
    if (kwargs != NULL && PyDict_GET_SIZE(kwargs) != 0) {
        PyErr_SetString(PyExc_TypeError, "FtStep takes positional arguments only");
        return -1;
    }
    if (self->initialised) {
        PyErr_SetString(PyExc_RuntimeError, "FtStep is initialised once");
        return -1;
    }
    if (!PyArg_ParseTuple(args, "OOOOOOOOOOOOOO" "O!" "OOOOO" "O!" "O" "U:FtStep", &clock,
                          &pose_at, &raw_filter, &ext_filter, &tolerance, &compensator, &encode,
                          &sink, &message_type, &publish_fn, &publish_pose,
                          &restart_motion, &wants, &control, &PyDict_Type, &flag_sets,
                          &pose_sources, &sources, &bits, &topics, &settle, &PyLong_Type,
                          &pose_offset_ns, &decimation, &tool)) {
        return -1;
    }
    /* flag_sets is a dict subclass (its __missing__ builds a set): checked as a dict */
    if (!PyDict_Check(pose_sources)) {
        PyErr_SetString(PyExc_TypeError, "FtStep: pose_sources must be a dict");
        return -1;
    }
    PyObject *bit_items[N_BITS];
    if (unpack(bits, bit_items, N_BITS, "bits") != 0) {
        return -1;
    }
    int bad_bits = 0;
    for (int i = 0; i < N_BITS; i++) {
        self->bits[i] = PyLong_AsLong(bit_items[i]);
        bad_bits |= self->bits[i] == -1 && PyErr_Occurred() != NULL;
        Py_DECREF(bit_items[i]);
    }
    self->settle_value = PyLong_AsLongLong(settle);
    if (bad_bits || (self->settle_value == -1 && PyErr_Occurred())) {
        return -1;
    }
    self->clock = Py_NewRef(clock);
    self->pose_at = Py_NewRef(pose_at);
    self->period_tolerance = Py_NewRef(tolerance);
    self->compensator = Py_NewRef(compensator);
    self->encode = Py_NewRef(encode);
    self->sink = Py_NewRef(sink);
    self->message_type = Py_NewRef(message_type);
    self->publish = Py_NewRef(publish_fn);
    self->publish_pose = Py_NewRef(publish_pose);
    self->restart_motion = Py_NewRef(restart_motion);
    self->wants = Py_NewRef(wants);
    self->control = Py_NewRef(control);
    self->flag_sets = Py_NewRef(flag_sets);
    self->pose_sources = Py_NewRef(pose_sources);
    self->settle = Py_NewRef(settle);
    self->pose_offset_ns = Py_NewRef(pose_offset_ns);
    self->decimation = Py_NewRef(decimation);
    self->tool = Py_NewRef(tool);
    if (take(clock, s_update, &self->clock_update) || filter_init(&self->raw, raw_filter) ||
        filter_init(&self->ext, ext_filter) ||
        take(compensator, s_constants, &self->constants) ||
        take(compensator, s_core_compensate, &self->core_compensate) ||
        take(compensator, s_compensate, &self->compensate) ||
        take(sink, s_put_protobuf, &self->put_protobuf) || take_puts(self, sink) ||
        take(control, s_publish, &self->control_publish) || take_control_topics(self, control) ||
        unpack(sources, self->sources, N_SOURCES, "sources") ||
        unpack(topics, self->topics, N_TOPICS, "topics")) {
        step_clear(self);
        return -1;
    }
    self->initialised = 1;
    return 0;
}

static PyTypeObject FtStepType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "ftbridge._sample_core.FtStep",
    .tp_doc = "Pipeline._process on its common configuration: step(pipeline, stamped) -> "
              "bool (see common/_ft_step.c).",
    .tp_basicsize = sizeof(FtStep),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)step_init,
    .tp_dealloc = (destructor)step_dealloc,
    .tp_traverse = (traverseproc)step_traverse,
    .tp_clear = (inquiry)step_clear,
};

static PyMethodDef step_methods[] = {
    {"step", (PyCFunction)(void (*)(void))step_call, METH_FASTCALL,
     "step(pipeline, stamped) -> bool: process one F/T sample as Pipeline._process; False "
     "(nothing done) for a sample without a device clock."},
    {NULL, NULL, 0, NULL},
};

int add_ft_step_type(PyObject *module)
{
    struct {
        PyObject **target;
        const char *text;
    } names[] = {
        {&s_host_ns, "host_ns"},
        {&s_sequence, "sequence"},
        {&s_device_time_ns, "device_time_ns"},
        {&s_payload, "payload"},
        {&s_wrench, "wrench"},
        {&s_healthy, "healthy"},
        {&s_saturated, "saturated"},
        {&s_settled, "settled"},
        {&s_update, "update"},
        {&s_step, "step"},
        {&s_initialised, "_initialised"},
        {&s_last_t_ns, "_last_t_ns"},
        {&s_x0, "_x0"},
        {&s_x1, "_x1"},
        {&s_K0, "_K0"},
        {&s_K1, "_K1"},
        {&s_dt, "_dt"},
        {&s_period_ns, "_period_ns"},
        {&s_core_step, "_core_step"},
        {&s_constants, "_constants"},
        {&s_core_compensate, "_core_compensate"},
        {&s_compensate, "compensate"},
        {&s_utc_offset_ns, "_utc_offset_ns"},
        {&s_last_raw, "_last_raw"},
        {&s_sensor_seq, "_sensor_seq"},
        {&s_seq, "_seq"},
        {&s_last_ft_device_ns, "_last_ft_device_ns"},
        {&s_ft_period_ns, "_ft_period_ns"},
        {&s_last_pose, "_last_pose"},
        {&s_motion_source, "_motion_source"},
        {&s_robot_clock_settled, "_robot_clock_settled"},
        {&s_tracker_clock_settled, "_tracker_clock_settled"},
        {&s_held, "_held"},
        {&s_held_since_ns, "_held_since_ns"},
        {&s_ext_suspect_until, "_ext_suspect_until"},
        {&s_last_compensated, "_last_compensated"},
        {&s_processed, "processed"},
        {&s_sensor_fault, "sensor_fault"},
        {&s_input_gaps, "input_gaps"},
        {&s_stale_pose, "stale_pose"},
        {&s_robot_pose, "robot_pose"},
        {&s_time_uncertain, "time_uncertain"},
        {&s_no_pose_yet, "no_pose_yet"},
        {&s_published, "published"},
        {&s_counters, "counters"},
        {&s_sensor, "sensor"},
        {&s_blank, ""},
        {&s_put_protobuf, "put_protobuf"},
        {&s_publisher_puts, "publisher_puts"},
        {&s_publish_errors, "publish_errors"},
        {&s_publish, "publish"},
        {&s_TOPICS, "TOPICS"},
        {&s_last_external, "last_external"},
    };
    for (size_t i = 0; i < sizeof names / sizeof names[0]; i++) {
        *names[i].target = PyUnicode_InternFromString(names[i].text);
        if (*names[i].target == NULL) {
            return -1;
        }
    }
    s_empty = PyTuple_New(0);
    s_origin = Py_BuildValue("(ii)", 0, 0);
    py_zero = PyLong_FromLong(0);
    py_one = PyLong_FromLong(1);
    py_two = PyLong_FromLong(2);
    py_three = PyLong_FromLong(3);
    if (s_empty == NULL || s_origin == NULL || py_zero == NULL || py_one == NULL ||
        py_two == NULL || py_three == NULL) {
        return -1;
    }
    FtStepType.tp_methods = step_methods;
    if (PyType_Ready(&FtStepType) < 0) {
        return -1;
    }
    Py_INCREF(&FtStepType);
    if (PyModule_AddObject(module, "FtStep", (PyObject *)&FtStepType) < 0) {
        Py_DECREF(&FtStepType);
        return -1;
    }
    return 0;
}
