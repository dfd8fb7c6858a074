/* FtStep, the compiled twin of the pipeline's per-sample processing on its common
 * configuration (_ft_step.c), added to the compiled core's module by its init. */
#ifndef FTBRIDGE_FT_STEP_H
#define FTBRIDGE_FT_STEP_H

#include <Python.h>

/* Add the type to ``module``: 0, or -1 with an exception set. */
int add_ft_step_type(PyObject *module);

#endif
