/* StreamClockCore, the compiled twin of StreamClock (_stream_clock.c), added to the
 * compiled core's module by its init. */
#ifndef FTBRIDGE_STREAM_CLOCK_H
#define FTBRIDGE_STREAM_CLOCK_H

#include <Python.h>

/* Add the type to ``module``: 0, or -1 with an exception set. */
int add_stream_clock_type(PyObject *module);

#endif
