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

/* wire_feedback(values, ratios, limits) -> list | None: quantize.WireValues.feedback, the same
   operations: per joint q, qd, r*qm, r*qmd range-checked against (scale, low, high), then
   round-half-even(v / scale) * scale, motor values divided by r after. None: a value the encoder
   refuses (NaN fails every comparison); Python then encodes for real and raises its message. */
static PyObject *wire_feedback(PyObject *Py_UNUSED(module), PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "wire_feedback: expected (values, ratios, limits)");
        return NULL;
    }
    double limit[4][3];
    if (!PyArg_ParseTuple(args[2], "(ddd)(ddd)(ddd)(ddd)", &limit[0][0], &limit[0][1], &limit[0][2],
                          &limit[1][0], &limit[1][1], &limit[1][2], &limit[2][0], &limit[2][1],
                          &limit[2][2], &limit[3][0], &limit[3][1], &limit[3][2]))
        return NULL;
    PyObject *values = PySequence_Fast(args[0], "values"), *ratios = NULL, *out = NULL;
    if (values == NULL) return NULL;
    ratios = PySequence_Fast(args[1], "ratios");
    if (ratios == NULL) goto done;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(ratios);
    if (PySequence_Fast_GET_SIZE(values) < 4 * n) {
        PyErr_SetString(PyExc_ValueError, "wire_feedback: expected 4 values per joint");
        goto done;
    }
    out = PyList_New(4 * n);
    if (out == NULL) goto done;
    for (Py_ssize_t i = 0; i < n; i++) {
        double ratio = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(ratios, i));
        double v[4];
        for (int j = 0; j < 4; j++) v[j] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(values, j * n + i));
        if (PyErr_Occurred()) {
            Py_CLEAR(out);
            goto done;
        }
        v[2] = v[2] * ratio;
        v[3] = v[3] * ratio;
        for (int j = 0; j < 4; j++) {
            if (!(limit[j][1] <= v[j] && v[j] <= limit[j][2])) {
                Py_CLEAR(out);
                Py_INCREF(Py_None);
                out = Py_None;
                goto done;
            }
        }
        for (int j = 0; j < 4; j++) {
            /* through an integer, as Python's round() returns one: -0.3 -> 0 -> +0.0, never -0.0 */
            double quantized = (double)(int64_t)nearbyint(v[j] / limit[j][0]) * limit[j][0];
            if (j >= 2) quantized = quantized / ratio;
            PyObject *item = PyFloat_FromDouble(quantized);
            if (item == NULL) {
                Py_CLEAR(out);
                goto done;
            }
            PyList_SET_ITEM(out, j * n + i, item);
        }
    }
done:
    Py_DECREF(values);
    Py_XDECREF(ratios);
    return out;
}

/* wire_torques(values, scale) -> list: quantize.WireValues.torques (round half to even of
   v / scale through an integer, times scale), for values already inside the wire's range. */
static PyObject *wire_torques(PyObject *Py_UNUSED(module), PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "wire_torques: expected (values, scale)");
        return NULL;
    }
    double scale = PyFloat_AsDouble(args[1]);
    if (scale == -1.0 && PyErr_Occurred()) return NULL;
    PyObject *values = PySequence_Fast(args[0], "values");
    if (values == NULL) return NULL;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(values);
    PyObject *out = PyList_New(n);
    for (Py_ssize_t i = 0; out != NULL && i < n; i++) {
        double v = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(values, i));
        PyObject *item = (v == -1.0 && PyErr_Occurred())
                             ? NULL
                             : PyFloat_FromDouble((double)(int64_t)nearbyint(v / scale) * scale);
        if (item == NULL) {
            Py_CLEAR(out);
            break;
        }
        PyList_SET_ITEM(out, i, item);
    }
    Py_DECREF(values);
    return out;
}

static PyMethodDef module_methods[] = {
    {"wire_torques", (PyCFunction)(void (*)(void))wire_torques, METH_FASTCALL,
     "wire_torques(values, scale) -> the torques as the drive decodes them"},
    {"wire_feedback", (PyCFunction)(void (*)(void))wire_feedback, METH_FASTCALL,
     "wire_feedback(values, ratios, limits) -> decoded feedback list, or None (encoder decides)"},
    {NULL, NULL, 0, NULL},
};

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
    .m_size = -1, .m_methods = module_methods,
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
