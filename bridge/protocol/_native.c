/* Bit packing and the E2E CRC of one drive-protocol message, compiled.

   Why C: in a running cycle the codec's Python loops (field shifts, the CRC table walk) take
   ~25 % of a host's CPU (py-spy, docs/performance.md); these are a few dozen integer operations a
   frame. A FramePlan does exactly what codec.py's _FastPacker does, in the same way:
     pack:   range check (low <= value <= high), round half to even of value / scale (nearbyint in
             the default rounding mode = Python's round), mask, shift into a little-endian word,
             CRC-8/0x1D from the seed over bytes 1..DLC-1 into byte 0;
     unpack: CRC check, fields out of the word, sign extension, raw * scale.
   Anything unusual (a value out of range, an int beyond 64 bits, a CRC mismatch) returns None and
   codec.py takes its Python path, which raises the message; tests prove the two byte-identical. */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#define MAX_FIELDS 16
#define MAX_DLC 16

typedef unsigned __int128 word_t;

typedef struct {
    int start, length, is_integer, is_signed;
    double scale, low, high;
} Field;

typedef struct {
    PyObject_HEAD
    int counter_start; /* -1: no alive counter */
    int crc, dlc, n_fields;
    Field fields[MAX_FIELDS];
    unsigned char table[256];
} FramePlan;

static word_t field_mask(int length) {
    return length >= 128 ? ~(word_t)0 : (((word_t)1 << length) - 1);
}

/* FramePlan(counter_start | None, crc, dlc, fields, crc_table)
   fields: tuple of (start, length, signed, is_integer, scale, low, high) */
static int plan_init(FramePlan *self, PyObject *args, PyObject *kwds) {
    (void)kwds;
    PyObject *counter_start, *fields;
    Py_buffer table;
    int crc, dlc;
    if (!PyArg_ParseTuple(args, "OpiOy*", &counter_start, &crc, &dlc, &fields, &table)) return -1;
    int ok = table.len == 256;
    if (ok) memcpy(self->table, table.buf, 256);
    PyBuffer_Release(&table);
    if (!ok) {
        PyErr_SetString(PyExc_ValueError, "crc_table: expected 256 bytes");
        return -1;
    }
    if (dlc < 1 || dlc > MAX_DLC) {
        PyErr_SetString(PyExc_ValueError, "dlc: expected 1..16");
        return -1;
    }
    self->counter_start = counter_start == Py_None ? -1 : (int)PyLong_AsLong(counter_start);
    if (PyErr_Occurred()) return -1;
    self->crc = crc;
    self->dlc = dlc;
    PyObject *fast = PySequence_Fast(fields, "fields");
    if (fast == NULL) return -1;
    Py_ssize_t count = PySequence_Fast_GET_SIZE(fast);
    if (count > MAX_FIELDS) {
        Py_DECREF(fast);
        PyErr_SetString(PyExc_ValueError, "fields: at most 16");
        return -1;
    }
    self->n_fields = (int)count;
    for (Py_ssize_t i = 0; i < count; i++) {
        Field *f = &self->fields[i];
        if (!PyArg_ParseTuple(PySequence_Fast_GET_ITEM(fast, i), "iippddd", &f->start, &f->length,
                              &f->is_signed, &f->is_integer, &f->scale, &f->low, &f->high)) {
            Py_DECREF(fast);
            return -1;
        }
        if (f->start < 0 || f->length < 1 || f->start + f->length > 8 * dlc) {
            Py_DECREF(fast);
            PyErr_SetString(PyExc_ValueError, "fields: a field outside the frame");
            return -1;
        }
    }
    Py_DECREF(fast);
    return 0;
}

/* pack(counter, seed, values) -> bytes, or None (out of range / not a number: Python decides) */
static PyObject *plan_pack(FramePlan *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "pack: expected (counter, seed, values)");
        return NULL;
    }
    word_t word = 0;
    if (self->counter_start >= 0) {
        long counter = PyLong_AsLong(args[0]);
        if (counter == -1 && PyErr_Occurred()) return NULL;
        word = (word_t)(uint64_t)counter << self->counter_start;
    }
    PyObject *fast = PySequence_Fast(args[2], "values");
    if (fast == NULL) return NULL;
    Py_ssize_t count = PySequence_Fast_GET_SIZE(fast);
    if (count > self->n_fields) count = self->n_fields; /* zip(fields, values, strict=False) */
    PyObject **items = PySequence_Fast_ITEMS(fast);
    for (Py_ssize_t i = 0; i < count; i++) {
        const Field *f = &self->fields[i];
        PyObject *item = items[i];
        int64_t raw;
        if (f->is_integer) {
            if (!PyLong_Check(item)) goto python_decides;
            int overflow = 0;
            long long value = PyLong_AsLongLongAndOverflow(item, &overflow);
            if (overflow || (value == -1 && PyErr_Occurred())) goto python_decides;
            if (!((double)value >= f->low && (double)value <= f->high)) goto python_decides;
            raw = value;
        } else {
            if (!PyFloat_Check(item)) goto python_decides; /* ints, bools ...: Python's path */
            double value = PyFloat_AS_DOUBLE(item);
            if (!(f->low <= value && value <= f->high)) goto python_decides;
            raw = (int64_t)nearbyint(value / f->scale);
        }
        word |= ((word_t)(uint64_t)raw & field_mask(f->length)) << f->start;
    }
    Py_DECREF(fast);
    unsigned char data[MAX_DLC];
    for (int b = 0; b < self->dlc; b++) data[b] = (unsigned char)(word >> (8 * b));
    if (self->crc) {
        long seed = PyLong_AsLong(args[1]);
        if (seed == -1 && PyErr_Occurred()) return NULL;
        unsigned char reg = (unsigned char)seed;
        for (int b = 1; b < self->dlc; b++) reg = self->table[reg ^ data[b]];
        data[0] = reg;
    }
    return PyBytes_FromStringAndSize((const char *)data, self->dlc);
python_decides:
    Py_DECREF(fast);
    PyErr_Clear();
    Py_RETURN_NONE;
}

/* unpack(data, seed) -> (counter | None, values), or None if the CRC does not match.
   seed: the E2E CRC register after the Data ID bytes, or -1 to skip the check. DLC is checked
   by the caller. */
static PyObject *plan_unpack(FramePlan *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "unpack: expected (data, seed)");
        return NULL;
    }
    Py_buffer view;
    if (PyObject_GetBuffer(args[0], &view, PyBUF_SIMPLE) < 0) return NULL;
    if (view.len != self->dlc) {
        PyBuffer_Release(&view);
        PyErr_SetString(PyExc_ValueError, "unpack: data length is not the DLC");
        return NULL;
    }
    const unsigned char *data = view.buf;
    long seed = PyLong_AsLong(args[1]);
    if (seed == -1 && PyErr_Occurred()) {
        PyBuffer_Release(&view);
        return NULL;
    }
    if (seed >= 0) {
        unsigned char reg = (unsigned char)seed;
        for (int b = 1; b < self->dlc; b++) reg = self->table[reg ^ data[b]];
        if (reg != data[0]) {
            PyBuffer_Release(&view);
            Py_RETURN_NONE;
        }
    }
    word_t word = 0;
    for (int b = self->dlc - 1; b >= 0; b--) word = (word << 8) | data[b];
    PyBuffer_Release(&view);
    PyObject *values = PyList_New(self->n_fields);
    if (values == NULL) return NULL;
    for (int i = 0; i < self->n_fields; i++) {
        const Field *f = &self->fields[i];
        word_t mask = field_mask(f->length);
        int64_t raw = (int64_t)(uint64_t)((word >> f->start) & mask);
        if (f->is_signed && (raw >> (f->length - 1)) & 1) raw -= (int64_t)(uint64_t)mask + 1;
        PyObject *item = f->is_integer ? PyLong_FromLongLong(raw) : PyFloat_FromDouble((double)raw * f->scale);
        if (item == NULL) {
            Py_DECREF(values);
            return NULL;
        }
        PyList_SET_ITEM(values, i, item);
    }
    PyObject *counter;
    if (self->counter_start < 0) {
        counter = Py_None;
        Py_INCREF(counter);
    } else {
        counter = PyLong_FromLong((long)((word >> self->counter_start) & 0xF));
        if (counter == NULL) {
            Py_DECREF(values);
            return NULL;
        }
    }
    return Py_BuildValue("(NN)", counter, values);
}

static PyMethodDef plan_methods[] = {
    {"pack", (PyCFunction)(void (*)(void))plan_pack, METH_FASTCALL,
     "pack(counter, seed, values) -> bytes, or None when Python's path must decide"},
    {"unpack", (PyCFunction)(void (*)(void))plan_unpack, METH_FASTCALL,
     "unpack(data, seed) -> (counter, values), or None on a CRC mismatch"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject FramePlanType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "bridge.protocol._native.FramePlan",
    .tp_basicsize = sizeof(FramePlan),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "One message's bit layout and E2E CRC (see bridge/protocol/codec.py).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)plan_init,
    .tp_methods = plan_methods,
};

static struct PyModuleDef native_module = {
    PyModuleDef_HEAD_INIT, .m_name = "bridge.protocol._native",
    .m_doc = "Compiled bit packing of the drive protocol (byte-identical to the Python path).",
    .m_size = -1,
};

PyMODINIT_FUNC PyInit__native(void) {
    if (PyType_Ready(&FramePlanType) < 0) return NULL;
    PyObject *module = PyModule_Create(&native_module);
    if (module == NULL) return NULL;
    Py_INCREF(&FramePlanType);
    if (PyModule_AddObject(module, "FramePlan", (PyObject *)&FramePlanType) < 0) {
        Py_DECREF(&FramePlanType);
        Py_DECREF(module);
        return NULL;
    }
    return module;
}
