/* PoseSyncCore, the compiled twin of the pose synchroniser's buffers and lookup
 * (_pose_sync.c), added to the compiled core's module by its init. */
#ifndef FTBRIDGE_POSE_SYNC_H
#define FTBRIDGE_POSE_SYNC_H

#include <Python.h>

/* Add the type to ``module``: 0, or -1 with an exception set. */
int add_pose_sync_type(PyObject *module);

#endif
