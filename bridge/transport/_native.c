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

/* ---- candump -L text (bridge/replay.py's reading of the controller's record) ----------------

   Why C: a replay's whole cycle must cost less than half the in-process run's (issue 26); in Python
   a recorded line takes 3-4 µs to split, convert and turn into a Frame, five lines a cycle. Each line
   is "(SECONDS.FRACTION) IFACE ID#DATA" with python-can's direction mark " R" or " T" optional;
   ID#R is a remote frame, ID##<flags nibble>DATA a CAN FD frame; an id of more than 3 hex digits is
   extended; blank lines are skipped. A line marked T (a frame the controller sent) becomes a tuple
   (id, data, is_fd, is_extended_id, is_remote), any other line a Frame. Anything else in the text,
   an id or a length a Frame refuses: None, and the Python reading runs and names the line. */

static int hex_value(unsigned char c) {
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    return -1;
}

static int is_blank(unsigned char c) { return c == ' ' || c == '\t'; }

/* One line [p, end) parsed into its parts; 0 when it is not a line this reader takes. */
typedef struct {
    double stamp;
    uint32_t id;
    int flags, length, mark; /* mark: 'R', 'T' or 0 */
    unsigned char data[64];
} line_t;

static int parse_line(const unsigned char *p, const unsigned char *end, line_t *out) {
    if (p >= end || *p != '(') return 0;
    const unsigned char *q = ++p;
    while (q < end && *q >= '0' && *q <= '9') q++;
    if (q == p || q >= end || *q != '.') return 0;
    q++;
    const unsigned char *fraction = q;
    while (q < end && *q >= '0' && *q <= '9') q++;
    if (q == fraction || q >= end || *q != ')') return 0;
    char number[64];
    if (q - p >= (Py_ssize_t)sizeof number) return 0;
    memcpy(number, p, (size_t)(q - p));
    number[q - p] = 0;
    out->stamp = PyOS_string_to_double(number, NULL, NULL);
    if (out->stamp == -1.0 && PyErr_Occurred()) {
        PyErr_Clear();
        return 0;
    }
    p = q + 1;
    if (p >= end || !is_blank(*p)) return 0;
    while (p < end && is_blank(*p)) p++;
    while (p < end && !is_blank(*p)) p++; /* the interface name */
    if (p >= end) return 0;
    while (p < end && is_blank(*p)) p++;
    const unsigned char *ident = p;
    uint32_t id = 0;
    while (p < end && hex_value(*p) >= 0 && p - ident < 8) id = id << 4 | (uint32_t)hex_value(*p++);
    int digits = (int)(p - ident);
    if (digits == 0 || p >= end || *p != '#') return 0;
    p++;
    int flags = digits > 3 ? FLAG_EXTENDED : 0, length = 0;
    if (p < end && *p == 'R') {
        flags |= FLAG_REMOTE;
        p++;
        if (p < end && hex_value(*p) >= 0) p++; /* candump's optional DLC digit of a remote frame */
    } else {
        if (p < end && *p == '#') {
            flags |= FLAG_FD;
            p++;
            if (p >= end || hex_value(*p) < 0) return 0; /* the FD flags nibble (BRS, ESI) */
            p++;
        }
        while (p + 1 < end && hex_value(p[0]) >= 0 && hex_value(p[1]) >= 0) {
            if (length == 64) return 0;
            out->data[length++] = (unsigned char)(hex_value(p[0]) << 4 | hex_value(p[1]));
            p += 2;
        }
        if (p < end && hex_value(*p) >= 0) return 0; /* an odd digit */
    }
    out->mark = 0;
    if (p < end && is_blank(*p)) {
        while (p < end && is_blank(*p)) p++;
        if (p < end && (*p == 'R' || *p == 'T')) out->mark = *p++;
        while (p < end && (is_blank(*p) || *p == '\r')) p++;
    }
    if (p < end && *p == '\r') p++;
    if (p != end) return 0;
    if (id > ((flags & FLAG_EXTENDED) ? 0x1FFFFFFFu : 0x7FFu) || !valid_length(length, flags & FLAG_FD)) return 0;
    out->id = id;
    out->flags = flags;
    out->length = length;
    return 1;
}

static PyObject *sent_tuple(const line_t *line) {
    return Py_BuildValue("(kNOOO)", (unsigned long)line->id,
                         PyBytes_FromStringAndSize((const char *)line->data, line->length),
                         (line->flags & FLAG_FD) ? Py_True : Py_False,
                         (line->flags & FLAG_EXTENDED) ? Py_True : Py_False,
                         (line->flags & FLAG_REMOTE) ? Py_True : Py_False);
}

/* parse_candump(text: bytes, frame_type) -> (stamps, frames, marks) | None */
static PyObject *parse_candump(PyObject *Py_UNUSED(module), PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2 || !PyBytes_Check(args[0]) || !PyType_Check(args[1])) {
        PyErr_SetString(PyExc_TypeError, "parse_candump: expected (bytes, Frame type)");
        return NULL;
    }
    if (bind_frame_type((PyTypeObject *)args[1]) < 0) return NULL;
    const unsigned char *text = (const unsigned char *)PyBytes_AS_STRING(args[0]);
    const unsigned char *end = text + PyBytes_GET_SIZE(args[0]);
    PyObject *stamps = PyList_New(0), *frames = PyList_New(0), *marks = PyList_New(0);
    PyObject *zero = PyFloat_FromDouble(0.0);
    if (!stamps || !frames || !marks || !zero) goto fail;
    line_t line;
    for (const unsigned char *p = text; p < end;) {
        const unsigned char *eol = memchr(p, '\n', (size_t)(end - p));
        const unsigned char *stop = eol ? eol : end;
        const unsigned char *first = p;
        while (first < stop && (is_blank(*first) || *first == '\r')) first++;
        if (first < stop) {
            if (!parse_line(p, stop, &line)) {
                Py_DECREF(stamps), Py_DECREF(frames), Py_DECREF(marks), Py_DECREF(zero);
                Py_RETURN_NONE;
            }
            PyObject *stamp = PyFloat_FromDouble(line.stamp);
            PyObject *item = line.mark == 'T' ? sent_tuple(&line)
                                              : new_frame(line.id, (const char *)line.data, line.length,
                                                          line.flags, zero);
            PyObject *mark = line.mark == 'R' ? Py_True : (line.mark == 'T' ? Py_False : Py_None);
            int failed = !stamp || !item || PyList_Append(stamps, stamp) || PyList_Append(frames, item) ||
                         PyList_Append(marks, mark);
            Py_XDECREF(stamp);
            Py_XDECREF(item);
            if (failed) goto fail;
        }
        p = eol ? eol + 1 : end;
    }
    Py_DECREF(zero);
    return Py_BuildValue("(NNN)", stamps, frames, marks);
fail:
    Py_XDECREF(stamps), Py_XDECREF(frames), Py_XDECREF(marks), Py_XDECREF(zero);
    return NULL;
}

static PyMethodDef module_methods[] = {
    {"unpack_bundle", (PyCFunction)(void (*)(void))unpack_bundle, METH_FASTCALL,
     "unpack_bundle(payload, timestamp, frame_type) -> frames of a valid bundle, or None"},
    {"parse_candump", (PyCFunction)(void (*)(void))parse_candump, METH_FASTCALL,
     "parse_candump(text, frame_type) -> (stamps, frames (sent: tuples), marks), or None"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef native_module = {
    PyModuleDef_HEAD_INIT, .m_name = "bridge.transport._native",
    .m_doc = "Compiled unpacking of the frame bundle (equal to bridge/transport/bundle.py) and "
             "reading of candump text (equal to bridge/replay.py's).",
    .m_size = -1, .m_methods = module_methods,
};

PyMODINIT_FUNC PyInit__native(void) { return PyModule_Create(&native_module); }
