/* The frame bundle taken apart, compiled (bridge/transport/bundle.py says what a bundle is).

   Why C: a Zenoh sample of one cycle's frames is unpacked in the receiving callback, on the
   cycle's critical path; in Python that is a struct read, five checks and a frozen Frame per frame
   (~1.1 µs each, measured), here ~0.1 µs. unpack_bundle(payload, timestamp, frame_type) returns the
   frames exactly as bundle.unpack_bundle builds them for a valid bundle, or None for anything else
   (another version, a truncated record, unknown flags, an id or a length a Frame refuses): then
   the Python path runs and raises the FrameError that names the fault. The frames are made as
   frame.trusted_frame makes them: the slots of the frozen dataclass set directly. */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <string.h>
#include "structmember.h"

#define BUNDLE_VERSION 1
#define FLAG_FD 0x01
#define FLAG_EXTENDED 0x02
#define FLAG_REMOTE 0x04
#define HEADER_SIZE 6 /* u32 id, u8 flags, u8 length */

/* The slots of the Frame type last seen, in its field order. */
static PyTypeObject *frame_type = NULL;
#define N_SLOTS 6
static Py_ssize_t slot_offset[N_SLOTS];
static const char *slot_names[N_SLOTS] = {"arbitration_id", "data",      "is_fd",
                                          "is_extended_id", "timestamp", "is_remote"};

static int bind_frame_type(PyTypeObject *type) {
    if (type == frame_type) return 0;
    for (int i = 0; i < N_SLOTS; i++) {
        PyObject *descr = PyObject_GetAttrString((PyObject *)type, slot_names[i]);
        if (descr == NULL) return -1;
        int ok = Py_IS_TYPE(descr, &PyMemberDescr_Type) &&
                 ((PyMemberDescrObject *)descr)->d_member->type == T_OBJECT_EX;
        if (ok) slot_offset[i] = ((PyMemberDescrObject *)descr)->d_member->offset;
        Py_DECREF(descr);
        if (!ok) {
            PyErr_Format(PyExc_TypeError, "unpack_bundle: %s.%s is not a slot", type->tp_name, slot_names[i]);
            return -1;
        }
    }
    Py_XDECREF(frame_type);
    Py_INCREF(type);
    frame_type = type;
    return 0;
}

static int valid_length(int length, int fd) {
    if (!fd) return length <= 8;
    return length <= 8 || length == 12 || length == 16 || length == 20 || length == 24 || length == 32 ||
           length == 48 || length == 64;
}

static PyObject *new_frame(uint32_t id, const char *data, int length, int flags, PyObject *timestamp) {
    PyObject *values[N_SLOTS] = {
        PyLong_FromUnsignedLong(id),
        PyBytes_FromStringAndSize(data, length),
        Py_NewRef((flags & FLAG_FD) ? Py_True : Py_False),
        Py_NewRef((flags & FLAG_EXTENDED) ? Py_True : Py_False),
        Py_NewRef(timestamp),
        Py_NewRef((flags & FLAG_REMOTE) ? Py_True : Py_False),
    };
    PyObject *frame = (values[0] && values[1]) ? frame_type->tp_alloc(frame_type, 0) : NULL;
    if (frame == NULL) {
        for (int i = 0; i < N_SLOTS; i++) Py_XDECREF(values[i]);
        return NULL;
    }
    for (int i = 0; i < N_SLOTS; i++) *(PyObject **)((char *)frame + slot_offset[i]) = values[i];
    return frame;
}

/* unpack_bundle(payload: bytes, timestamp: float, frame_type) -> list[Frame] | None */
static PyObject *unpack_bundle(PyObject *Py_UNUSED(module), PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 3 || !PyBytes_Check(args[0]) || !PyFloat_Check(args[1]) || !PyType_Check(args[2])) {
        PyErr_SetString(PyExc_TypeError, "unpack_bundle: expected (bytes, float, Frame type)");
        return NULL;
    }
    if (bind_frame_type((PyTypeObject *)args[2]) < 0) return NULL;
    const unsigned char *payload = (const unsigned char *)PyBytes_AS_STRING(args[0]);
    Py_ssize_t end = PyBytes_GET_SIZE(args[0]);
    if (end < 1 || payload[0] != BUNDLE_VERSION) Py_RETURN_NONE;
    /* First pass: every record whole and valid, or None (nothing built). */
    int count = 0;
    for (Py_ssize_t offset = 1; offset < end; count++) {
        if (end - offset < HEADER_SIZE) Py_RETURN_NONE;
        const unsigned char *h = payload + offset;
        uint32_t id = (uint32_t)h[0] | (uint32_t)h[1] << 8 | (uint32_t)h[2] << 16 | (uint32_t)h[3] << 24;
        int flags = h[4], length = h[5];
        offset += HEADER_SIZE;
        if (end - offset < length || (flags & ~(FLAG_FD | FLAG_EXTENDED | FLAG_REMOTE))) Py_RETURN_NONE;
        if ((flags & FLAG_REMOTE) && (length || (flags & FLAG_FD))) Py_RETURN_NONE; /* RTR: no data */
        if (id > ((flags & FLAG_EXTENDED) ? 0x1FFFFFFFu : 0x7FFu)) Py_RETURN_NONE;
        if (!valid_length(length, flags & FLAG_FD)) Py_RETURN_NONE;
        offset += length;
    }
    PyObject *frames = PyList_New(count);
    if (frames == NULL) return NULL;
    Py_ssize_t offset = 1;
    for (int i = 0; i < count; i++) {
        const unsigned char *h = payload + offset;
        uint32_t id = (uint32_t)h[0] | (uint32_t)h[1] << 8 | (uint32_t)h[2] << 16 | (uint32_t)h[3] << 24;
        int flags = h[4], length = h[5];
        PyObject *frame = new_frame(id, (const char *)h + HEADER_SIZE, length, flags, args[1]);
        if (frame == NULL) {
            Py_DECREF(frames);
            return NULL;
        }
        PyList_SET_ITEM(frames, i, frame);
        offset += HEADER_SIZE + length;
    }
    return frames;
}

static PyMethodDef module_methods[] = {
    {"unpack_bundle", (PyCFunction)(void (*)(void))unpack_bundle, METH_FASTCALL,
     "unpack_bundle(payload, timestamp, frame_type) -> frames of a valid bundle, or None"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef native_module = {
    PyModuleDef_HEAD_INIT, .m_name = "bridge.transport._native",
    .m_doc = "Compiled unpacking of the frame bundle (equal to bridge/transport/bundle.py).",
    .m_size = -1, .m_methods = module_methods,
};

PyMODINIT_FUNC PyInit__native(void) { return PyModule_Create(&native_module); }
