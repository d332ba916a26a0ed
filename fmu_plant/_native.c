/* One plant step as one call: fmi2SetReal, fmi2DoStep, fmi2GetReal of an instantiated FMU.

   Why C: through ctypes each FMI call costs ~1-1.5 us of argument conversion, three a cycle, plus
   copying the values in and out of ctypes arrays; here the three calls and the copies are one
   Python call. The functions are the ones fmpy loaded from the FMU's binary (any FMI 2.0 FMU,
   not only ours), called with the same arguments as fmu_plant/fastio.py's FastStepper, so the
   FMU computes exactly the same thing. Statuses above fmi2Warning are returned, not raised:
   fastio.py words the error with the FMU's own log. */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stddef.h>
#include <stdint.h>

typedef void *fmi2Component;
typedef unsigned int fmi2ValueReference;
typedef double fmi2Real;
typedef int fmi2Boolean;
typedef int fmi2Status; /* fmi2OK 0, fmi2Warning 1, fmi2Discard 2, fmi2Error 3, fmi2Fatal 4, fmi2Pending 5 */
typedef fmi2Status (*SetRealFn)(fmi2Component, const fmi2ValueReference[], size_t, const fmi2Real[]);
typedef fmi2Status (*GetRealFn)(fmi2Component, const fmi2ValueReference[], size_t, fmi2Real[]);
typedef fmi2Status (*DoStepFn)(fmi2Component, fmi2Real, fmi2Real, fmi2Boolean);

typedef struct {
    PyObject_HEAD
    SetRealFn set_real;
    DoStepFn do_step;
    GetRealFn get_real;
    fmi2Component component;
    Py_ssize_t n_in, n_out;
    fmi2ValueReference *in_vrs, *out_vrs;
    fmi2Real *inputs, *outputs;
} Stepper;

static void stepper_dealloc(Stepper *self) {
    PyMem_Free(self->in_vrs);
    PyMem_Free(self->out_vrs);
    PyMem_Free(self->inputs);
    PyMem_Free(self->outputs);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static void *address(PyObject *value) {
    return (void *)(uintptr_t)PyLong_AsUnsignedLongLong(value);
}

static int read_vrs(PyObject *seq, Py_ssize_t *count, fmi2ValueReference **out) {
    PyObject *fast = PySequence_Fast(seq, "value references");
    if (fast == NULL) return -1;
    *count = PySequence_Fast_GET_SIZE(fast);
    *out = PyMem_Calloc(*count > 0 ? *count : 1, sizeof(fmi2ValueReference));
    if (*out == NULL) {
        Py_DECREF(fast);
        PyErr_NoMemory();
        return -1;
    }
    for (Py_ssize_t i = 0; i < *count; i++) {
        unsigned long vr = PyLong_AsUnsignedLong(PySequence_Fast_GET_ITEM(fast, i));
        if (PyErr_Occurred()) {
            Py_DECREF(fast);
            return -1;
        }
        (*out)[i] = (fmi2ValueReference)vr;
    }
    Py_DECREF(fast);
    return 0;
}

/* Stepper(set_real, do_step, get_real, component, input_vrs, output_vrs): addresses as ints */
static int stepper_init(Stepper *self, PyObject *args, PyObject *kwds) {
    (void)kwds;
    PyObject *set_real, *do_step, *get_real, *component, *in_vrs, *out_vrs;
    if (!PyArg_ParseTuple(args, "OOOOOO", &set_real, &do_step, &get_real, &component, &in_vrs, &out_vrs))
        return -1;
    self->set_real = (SetRealFn)address(set_real);
    self->do_step = (DoStepFn)address(do_step);
    self->get_real = (GetRealFn)address(get_real);
    self->component = address(component);
    if (PyErr_Occurred()) return -1;
    if (!self->set_real || !self->do_step || !self->get_real || !self->component) {
        PyErr_SetString(PyExc_ValueError, "Stepper: a null function or component");
        return -1;
    }
    if (read_vrs(in_vrs, &self->n_in, &self->in_vrs) < 0) return -1;
    if (read_vrs(out_vrs, &self->n_out, &self->out_vrs) < 0) return -1;
    self->inputs = PyMem_Calloc(self->n_in > 0 ? self->n_in : 1, sizeof(fmi2Real));
    self->outputs = PyMem_Calloc(self->n_out > 0 ? self->n_out : 1, sizeof(fmi2Real));
    if (!self->inputs || !self->outputs) {
        PyErr_NoMemory();
        return -1;
    }
    return 0;
}

/* step(time, step_size, inputs) -> list of outputs, or ("fmi2SetReal" | ..., status) on an error */
static PyObject *stepper_step(Stepper *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "step: expected (time, step_size, inputs)");
        return NULL;
    }
    double time = PyFloat_AsDouble(args[0]), step = PyFloat_AsDouble(args[1]);
    if (PyErr_Occurred()) return NULL;
    PyObject *fast = PySequence_Fast(args[2], "inputs");
    if (fast == NULL) return NULL;
    if (PySequence_Fast_GET_SIZE(fast) != self->n_in) {
        Py_DECREF(fast);
        PyErr_Format(PyExc_ValueError, "step: expected %zd inputs", self->n_in);
        return NULL;
    }
    PyObject **items = PySequence_Fast_ITEMS(fast);
    for (Py_ssize_t i = 0; i < self->n_in; i++) {
        self->inputs[i] = PyFloat_AsDouble(items[i]);
        if (self->inputs[i] == -1.0 && PyErr_Occurred()) {
            Py_DECREF(fast);
            return NULL;
        }
    }
    Py_DECREF(fast);
    fmi2Status status = self->set_real(self->component, self->in_vrs, (size_t)self->n_in, self->inputs);
    if (status > 1) return Py_BuildValue("(si)", "fmi2SetReal", status);
    status = self->do_step(self->component, time, step, 1);
    if (status > 1) return Py_BuildValue("(si)", "fmi2DoStep", status);
    status = self->get_real(self->component, self->out_vrs, (size_t)self->n_out, self->outputs);
    if (status > 1) return Py_BuildValue("(si)", "fmi2GetReal", status);
    PyObject *list = PyList_New(self->n_out);
    if (list == NULL) return NULL;
    for (Py_ssize_t i = 0; i < self->n_out; i++) {
        PyObject *item = PyFloat_FromDouble(self->outputs[i]);
        if (item == NULL) {
            Py_DECREF(list);
            return NULL;
        }
        PyList_SET_ITEM(list, i, item);
    }
    return list;
}

static PyMethodDef stepper_methods[] = {
    {"step", (PyCFunction)(void (*)(void))stepper_step, METH_FASTCALL,
     "step(time, step_size, inputs) -> outputs list, or (function, status) on an error"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject StepperType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "fmu_plant._native.Stepper",
    .tp_basicsize = sizeof(Stepper),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "setReal + doStep + getReal of an FMI 2.0 instance in one call (see fastio.py).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)stepper_init,
    .tp_dealloc = (destructor)stepper_dealloc,
    .tp_methods = stepper_methods,
};

static struct PyModuleDef native_module = {
    PyModuleDef_HEAD_INIT, .m_name = "fmu_plant._native",
    .m_doc = "One FMI 2.0 co-simulation step as one call.", .m_size = -1,
};

PyMODINIT_FUNC PyInit__native(void) {
    if (PyType_Ready(&StepperType) < 0) return NULL;
    PyObject *module = PyModule_Create(&native_module);
    if (module == NULL) return NULL;
    Py_INCREF(&StepperType);
    if (PyModule_AddObject(module, "Stepper", (PyObject *)&StepperType) < 0) {
        Py_DECREF(&StepperType);
        Py_DECREF(module);
        return NULL;
    }
    return module;
}
