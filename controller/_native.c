/* The BSS controller step with unit input gains (G0 = J0 = I), compiled.

   Why C: the Python step is a flat profile of small float operations (no function above a few
   per cent, docs/performance.md); interpreting them costs ~20 us a step where the arithmetic is
   well under one. This is the same computation as controller/core.py's Python path for
   approximator = "bss" and input_gain_scaling = "unit", in the same order, operation by operation,
   so the two agree bit for bit (tests/test_controller_native.py): built without FMA contraction
   (-ffp-contract=off) and without -ffast-math; sums run left to right from 0.0 as Python's loops do.

   One Kernel object holds the controller's whole state (lambda, z, x_c, the held inputs, the
   weights); core.py keeps the reference signal, the interval's transition (scipy's expm, handed in
   as sparse rows) and every error message. */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

/* Blocks of the linear state s (n entries each) and of the held inputs, as in core.py. */
enum { L1, L2, L3, L4, Z1, Z2, Z3, Z4, C2, C3, C4, N_STATE_BLOCKS };
enum { D2, D3, D4, DU, N_INPUT_BLOCKS };
/* Per-joint constants, in the order of core.py's _joint_constants. */
/* Weights per approximator the kernel takes (degree <= 63); core.py uses Python beyond. */
#define MAX_SIZE 64
enum { K1, K2, K3, K4, P1, P2, P3, P4, IT2, IT3, IT4, LIMIT, N_JOINT_CONSTANTS };

typedef struct {
    PyObject_HEAD
    int n, size;                       /* joints; weights per approximator (m + 1) */
    int phillips, clip, use_reference, fix_a, adapt;
    double offset, scale;
    double *coeffs, *q_powers, *jc;
    double *state, *held, *u, *v2, *v4;
    double *theta1, *theta2, *phi, *f1, *f2;
    double *w, *xc, *v, *q_ref, *q;
    double *x, *inputs;                /* scratch: [s; held] and the parsed measurement */
    double theta1_init, theta2_init;
    PyObject *init_args;               /* kept for copies */
    /* the interval's transition [Ad | Bd] as sparse rows, and the weights' ZOH coefficients */
    int has_interval, nnz;
    int *row_start, *cols;
    double *vals, *a1, *c1, *a2, *c2;
} Kernel;

static double *alloc_doubles(Py_ssize_t count) {
    double *p = PyMem_Calloc(count > 0 ? count : 1, sizeof(double));
    if (p == NULL) PyErr_NoMemory();
    return p;
}

/* A sequence of exactly `count` numbers into out; -1 with a Python error otherwise. */
static int read_doubles(PyObject *seq, Py_ssize_t count, double *out, const char *what) {
    PyObject *fast = PySequence_Fast(seq, what);
    if (fast == NULL) return -1;
    if (PySequence_Fast_GET_SIZE(fast) != count) {
        Py_DECREF(fast);
        PyErr_Format(PyExc_ValueError, "%s: expected %zd values", what, count);
        return -1;
    }
    PyObject **items = PySequence_Fast_ITEMS(fast);
    for (Py_ssize_t i = 0; i < count; i++) {
        out[i] = PyFloat_AsDouble(items[i]);
        if (out[i] == -1.0 && PyErr_Occurred()) {
            Py_DECREF(fast);
            return -1;
        }
    }
    Py_DECREF(fast);
    return 0;
}

/* A measurement entry: n numbers whose left-to-right sum is finite (core.py's _floats rule).
   0 if usable; 1 if not (no Python error set: core.py then raises its own message). */
static int read_measurement(PyObject *seq, int n, double *out) {
    PyObject *fast = PySequence_Fast(seq, "measurement");
    if (fast == NULL) {
        PyErr_Clear();
        return 1;
    }
    if (PySequence_Fast_GET_SIZE(fast) != n) {
        Py_DECREF(fast);
        return 1;
    }
    PyObject **items = PySequence_Fast_ITEMS(fast);
    double total = 0.0;
    for (int i = 0; i < n; i++) {
        PyObject *item = items[i];
        if (PyBool_Check(item) || !(PyFloat_Check(item) || PyLong_Check(item))) {
            /* numpy scalars other than float64, strings ...: core.py decides */
            Py_DECREF(fast);
            return 1;
        }
        out[i] = PyFloat_AsDouble(item);
        if (out[i] == -1.0 && PyErr_Occurred()) {
            PyErr_Clear();
            Py_DECREF(fast);
            return 1;
        }
        total += out[i];
    }
    Py_DECREF(fast);
    return isfinite(total) ? 0 : 1;
}

static PyObject *list_of(const double *values, Py_ssize_t count) {
    PyObject *list = PyList_New(count);
    if (list == NULL) return NULL;
    for (Py_ssize_t i = 0; i < count; i++) {
        PyObject *item = PyFloat_FromDouble(values[i]);
        if (item == NULL) {
            Py_DECREF(list);
            return NULL;
        }
        PyList_SET_ITEM(list, i, item);
    }
    return list;
}

static PyObject *rows_of(const double *values, int rows, int cols) {
    PyObject *list = PyList_New(rows);
    if (list == NULL) return NULL;
    for (int r = 0; r < rows; r++) {
        PyObject *row = list_of(values + (Py_ssize_t)r * cols, cols);
        if (row == NULL) {
            Py_DECREF(list);
            return NULL;
        }
        PyList_SET_ITEM(list, r, row);
    }
    return list;
}

static void kernel_free_interval(Kernel *self) {
    PyMem_Free(self->row_start);
    PyMem_Free(self->cols);
    PyMem_Free(self->vals);
    PyMem_Free(self->a1);
    PyMem_Free(self->c1);
    PyMem_Free(self->a2);
    PyMem_Free(self->c2);
    self->row_start = self->cols = NULL;
    self->vals = self->a1 = self->c1 = self->a2 = self->c2 = NULL;
    self->has_interval = 0;
}

static void kernel_dealloc(Kernel *self) {
    double **arrays[] = {&self->coeffs, &self->q_powers, &self->jc, &self->state, &self->held,
                         &self->u, &self->v2, &self->v4, &self->theta1, &self->theta2, &self->phi,
                         &self->f1, &self->f2, &self->w, &self->xc, &self->v, &self->q_ref,
                         &self->q, &self->x, &self->inputs};
    for (size_t i = 0; i < sizeof(arrays) / sizeof(arrays[0]); i++) {
        PyMem_Free(*arrays[i]);
        *arrays[i] = NULL;
    }
    kernel_free_interval(self);
    Py_CLEAR(self->init_args);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static void kernel_reset_state(Kernel *self) {
    int n = self->n, size = self->size;
    memset(self->state, 0, sizeof(double) * N_STATE_BLOCKS * n);
    memset(self->held, 0, sizeof(double) * N_INPUT_BLOCKS * n);
    memset(self->u, 0, sizeof(double) * n);
    memset(self->v2, 0, sizeof(double) * n);
    memset(self->v4, 0, sizeof(double) * n);
    memset(self->phi, 0, sizeof(double) * n * size);
    for (int i = 0; i < n * size; i++) {
        self->theta1[i] = self->theta1_init;
        self->theta2[i] = self->theta2_init;
    }
}

/* Kernel(n, coeffs, q_powers, joint_constants, offset, scale, clip, phillips, use_reference,
          fix_a, adapt, theta1_init, theta2_init) */
static int kernel_init(Kernel *self, PyObject *args, PyObject *kwds) {
    (void)kwds;
    int n, clip, phillips, use_reference, fix_a, adapt;
    PyObject *coeffs, *q_powers, *joint_constants;
    double offset, scale, theta1_init, theta2_init;
    if (!PyArg_ParseTuple(args, "iOOOddpppppdd", &n, &coeffs, &q_powers, &joint_constants, &offset,
                          &scale, &clip, &phillips, &use_reference, &fix_a, &adapt, &theta1_init,
                          &theta2_init))
        return -1;
    if (n < 1) {
        PyErr_SetString(PyExc_ValueError, "n_joint: expected >= 1");
        return -1;
    }
    Py_ssize_t size = PySequence_Size(coeffs);
    if (size < 1 || size > MAX_SIZE) {
        if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "coeffs: expected 1..64 values");
        return -1;
    }
    self->n = n;
    self->size = (int)size;
    self->offset = offset;
    self->scale = scale;
    self->clip = clip;
    self->phillips = phillips;
    self->use_reference = use_reference;
    self->fix_a = fix_a;
    self->adapt = adapt;
    self->theta1_init = theta1_init;
    self->theta2_init = theta2_init;
    double **arrays[] = {&self->coeffs, &self->q_powers, &self->jc, &self->state, &self->held,
                         &self->u, &self->v2, &self->v4, &self->theta1, &self->theta2, &self->phi,
                         &self->f1, &self->f2, &self->w, &self->xc, &self->v, &self->q_ref,
                         &self->q, &self->x, &self->inputs};
    Py_ssize_t counts[] = {size, size - 1, (Py_ssize_t)N_JOINT_CONSTANTS * n, N_STATE_BLOCKS * n,
                           N_INPUT_BLOCKS * n, n, n, n, n * size, n * size, n * size, n, n,
                           4 * n, 3 * n, 4 * n, n, n, (N_STATE_BLOCKS + N_INPUT_BLOCKS) * n, 7 * n};
    for (size_t i = 0; i < sizeof(arrays) / sizeof(arrays[0]); i++) {
        PyMem_Free(*arrays[i]);
        if ((*arrays[i] = alloc_doubles(counts[i])) == NULL) return -1;
    }
    if (read_doubles(coeffs, size, self->coeffs, "coeffs") < 0) return -1;
    if (read_doubles(q_powers, size - 1, self->q_powers, "q_powers") < 0) return -1;
    PyObject *rows = PySequence_Fast(joint_constants, "joint_constants");
    if (rows == NULL) return -1;
    if (PySequence_Fast_GET_SIZE(rows) != n) {
        Py_DECREF(rows);
        PyErr_SetString(PyExc_ValueError, "joint_constants: expected one row per joint");
        return -1;
    }
    for (int i = 0; i < n; i++) {
        if (read_doubles(PySequence_Fast_GET_ITEM(rows, i), N_JOINT_CONSTANTS,
                         self->jc + (Py_ssize_t)i * N_JOINT_CONSTANTS, "joint_constants") < 0) {
            Py_DECREF(rows);
            return -1;
        }
    }
    Py_DECREF(rows);
    Py_INCREF(args);
    Py_XSETREF(self->init_args, args);
    kernel_reset_state(self);
    return 0;
}

/* __deepcopy__(memo) / __copy__(): a kernel with the same constants, state and interval. */
static PyObject *kernel_clone(Kernel *self, PyObject *const *Py_UNUSED(args), Py_ssize_t Py_UNUSED(nargs)) {
    Kernel *other = (Kernel *)PyObject_CallObject((PyObject *)Py_TYPE(self), self->init_args);
    if (other == NULL) return NULL;
    int n = self->n, size = self->size;
    struct { double *from, *to; Py_ssize_t count; } copies[] = {
        {self->state, other->state, N_STATE_BLOCKS * n}, {self->held, other->held, N_INPUT_BLOCKS * n},
        {self->u, other->u, n}, {self->v2, other->v2, n}, {self->v4, other->v4, n},
        {self->theta1, other->theta1, n * size}, {self->theta2, other->theta2, n * size},
        {self->phi, other->phi, n * size}, {self->f1, other->f1, n}, {self->f2, other->f2, n},
        {self->w, other->w, 4 * n}, {self->xc, other->xc, 3 * n}, {self->v, other->v, 4 * n},
        {self->q_ref, other->q_ref, n}, {self->q, other->q, n},
    };
    for (size_t i = 0; i < sizeof(copies) / sizeof(copies[0]); i++)
        memcpy(copies[i].to, copies[i].from, sizeof(double) * copies[i].count);
    if (self->has_interval) {
        int n_rows = N_STATE_BLOCKS * n, nnz = self->nnz;
        other->row_start = PyMem_Calloc(n_rows + 1, sizeof(int));
        other->cols = PyMem_Calloc(nnz > 0 ? nnz : 1, sizeof(int));
        other->vals = alloc_doubles(nnz);
        other->a1 = alloc_doubles(n);
        other->c1 = alloc_doubles(n);
        other->a2 = alloc_doubles(n);
        other->c2 = alloc_doubles(n);
        if (!other->row_start || !other->cols || !other->vals || !other->a1 || !other->c1 ||
            !other->a2 || !other->c2) {
            Py_DECREF(other);
            return PyErr_NoMemory();
        }
        memcpy(other->row_start, self->row_start, sizeof(int) * (n_rows + 1));
        memcpy(other->cols, self->cols, sizeof(int) * nnz);
        memcpy(other->vals, self->vals, sizeof(double) * nnz);
        memcpy(other->a1, self->a1, sizeof(double) * n);
        memcpy(other->c1, self->c1, sizeof(double) * n);
        memcpy(other->a2, self->a2, sizeof(double) * n);
        memcpy(other->c2, self->c2, sizeof(double) * n);
        other->nnz = nnz;
        other->has_interval = 1;
    }
    return (PyObject *)other;
}

static PyObject *kernel_reset(Kernel *self, PyObject *Py_UNUSED(ignored)) {
    kernel_reset_state(self);
    Py_RETURN_NONE;
}

/* set_interval(row_start, cols, vals, a1, c1, a2, c2): [Ad | Bd] by rows (CSR) and the weights'
   a = exp(-gamma delta h), c per joint, for the interval the next steps advance over. */
static PyObject *kernel_set_interval(Kernel *self, PyObject *args) {
    PyObject *row_start, *cols, *vals, *a1, *c1, *a2, *c2;
    if (!PyArg_ParseTuple(args, "OOOOOOO", &row_start, &cols, &vals, &a1, &c1, &a2, &c2)) return NULL;
    int n = self->n, n_rows = N_STATE_BLOCKS * n, n_cols = (N_STATE_BLOCKS + N_INPUT_BLOCKS) * n;
    Py_ssize_t nnz = PySequence_Size(vals);
    if (nnz < 0) return NULL;
    kernel_free_interval(self);
    self->row_start = PyMem_Calloc(n_rows + 1, sizeof(int));
    self->cols = PyMem_Calloc(nnz > 0 ? nnz : 1, sizeof(int));
    self->vals = alloc_doubles(nnz);
    self->a1 = alloc_doubles(n);
    self->c1 = alloc_doubles(n);
    self->a2 = alloc_doubles(n);
    self->c2 = alloc_doubles(n);
    if (!self->row_start || !self->cols || !self->vals || !self->a1 || !self->c1 || !self->a2 ||
        !self->c2) {
        kernel_free_interval(self);
        return PyErr_NoMemory();
    }
    double *scratch = alloc_doubles(n_rows + 1 > nnz ? n_rows + 1 : nnz);
    if (scratch == NULL) {
        kernel_free_interval(self);
        return NULL;
    }
    int ok = read_doubles(row_start, n_rows + 1, scratch, "row_start") == 0;
    for (int r = 0; ok && r <= n_rows; r++) self->row_start[r] = (int)scratch[r];
    ok = ok && read_doubles(cols, nnz, scratch, "cols") == 0;
    for (Py_ssize_t k = 0; ok && k < nnz; k++) {
        self->cols[k] = (int)scratch[k];
        if (self->cols[k] < 0 || self->cols[k] >= n_cols) {
            PyErr_SetString(PyExc_ValueError, "cols: column out of range");
            ok = 0;
        }
    }
    PyMem_Free(scratch);
    ok = ok && self->row_start[0] == 0 && self->row_start[n_rows] == nnz;
    if (ok) {
        for (int r = 0; r < n_rows; r++) ok = ok && self->row_start[r] <= self->row_start[r + 1];
        if (!ok && !PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "row_start: not a CSR index");
    } else if (!PyErr_Occurred()) {
        PyErr_SetString(PyExc_ValueError, "row_start: not a CSR index");
    }
    ok = ok && read_doubles(vals, nnz, self->vals, "vals") == 0 &&
         read_doubles(a1, n, self->a1, "a1") == 0 && read_doubles(c1, n, self->c1, "c1") == 0 &&
         read_doubles(a2, n, self->a2, "a2") == 0 && read_doubles(c2, n, self->c2, "c2") == 0;
    if (!ok) {
        kernel_free_interval(self);
        return NULL;
    }
    self->nnz = (int)nnz;
    self->has_interval = 1;
    Py_RETURN_NONE;
}

/* Phi at one unmapped scalar s (core.py: BssRegressor.basis_list), into out[0..size). */
static void basis(const Kernel *self, double s, double *out) {
    int m = self->size - 1;
    double x = (s + self->offset) / self->scale;
    if (self->clip) x = x < 0.0 ? 0.0 : (x > 1.0 ? 1.0 : x);
    double t[MAX_SIZE];
    double acc = 1.0;
    t[0] = 1.0;
    if (self->phillips) {
        for (int j = 0; j < m; j++) {
            acc *= 1.0 - self->q_powers[j] * x;
            t[j + 1] = acc;
        }
    } else {
        double one_minus_x = 1.0 - x;
        for (int j = 0; j < m; j++) {
            acc *= one_minus_x;
            t[j + 1] = acc;
        }
    }
    double x_power = 1.0;
    for (int k = 0; k <= m; k++) {
        out[k] = self->coeffs[k] * x_power * t[m - k];
        x_power *= x;
    }
}

/* step(first, q, qd, qm, qmd, tau_applied | None, q_ref, q_ref_dot) -> list u, or None when a
   measurement entry is not n numbers with a finite sum (nothing changed; core.py raises). */
static PyObject *kernel_step(Kernel *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 8) {
        PyErr_SetString(PyExc_TypeError, "step: expected 8 arguments");
        return NULL;
    }
    int first = PyObject_IsTrue(args[0]);
    if (first < 0) return NULL;
    const int n = self->n, size = self->size;
    double *in = self->inputs; /* q, qd, qm, qmd, tau_applied, q_ref, q_ref_dot */
    for (int j = 0; j < 4; j++)
        if (read_measurement(args[1 + j], n, in + j * n)) Py_RETURN_NONE;
    int has_tau = !first && args[5] != Py_None;
    if (has_tau && read_measurement(args[5], n, in + 4 * n)) Py_RETURN_NONE;
    if (read_doubles(args[6], n, in + 5 * n, "q_ref") < 0) return NULL;
    if (read_doubles(args[7], n, in + 6 * n, "q_ref_dot") < 0) return NULL;
    const double *q = in, *qd = in + n, *qm = in + 2 * n, *qmd = in + 3 * n, *tau = in + 4 * n;
    const double *q_ref = in + 5 * n, *q_ref_dot = in + 6 * n;
    double *s = self->state, *held = self->held;

    if (!first) {
        if (!self->has_interval) {
            PyErr_SetString(PyExc_RuntimeError, "step: no interval set (set_interval first)");
            return NULL;
        }
        if (has_tau)
            for (int i = 0; i < n; i++) held[DU * n + i] = tau[i] - self->u[i];
        /* s <- [Ad | Bd] [s; held], each row summed left to right from 0.0 */
        int n_state = N_STATE_BLOCKS * n;
        memcpy(self->x, s, sizeof(double) * n_state);
        memcpy(self->x + n_state, held, sizeof(double) * N_INPUT_BLOCKS * n);
        for (int r = 0; r < n_state; r++) {
            double acc = 0.0;
            for (int k = self->row_start[r]; k < self->row_start[r + 1]; k++)
                acc += self->vals[k] * self->x[self->cols[k]];
            s[r] = acc;
        }
        if (self->adapt) {
            for (int i = 0; i < n; i++) {
                double decay1 = self->a1[i], step1 = self->c1[i] * self->v2[i];
                double decay2 = self->a2[i], step2 = self->c2[i] * self->v4[i];
                double *t1 = self->theta1 + (Py_ssize_t)i * size, *t2 = self->theta2 + (Py_ssize_t)i * size;
                const double *phi = self->phi + (Py_ssize_t)i * size;
                for (int k = 0; k < size; k++) {
                    t1[k] = decay1 * t1[k] + step1 * phi[k];
                    t2[k] = decay2 * t2[k] + step2 * phi[k];
                }
            }
        }
    }

    const double *source = self->use_reference ? q_ref : q;
    for (int i = 0; i < n; i++) {
        double *phi = self->phi + (Py_ssize_t)i * size;
        const double *t1 = self->theta1 + (Py_ssize_t)i * size, *t2 = self->theta2 + (Py_ssize_t)i * size;
        basis(self, source[i], phi);
        double s1 = 0.0, s2 = 0.0;
        for (int k = 0; k < size; k++) {
            s1 += t1[k] * phi[k];
            s2 += t2[k] * phi[k];
        }
        self->f1[i] = s1;
        self->f2[i] = s2;
    }

    /* Steps 1-4 for G0 = J0 = I (core.py: Controller._chain_unit_gain), one pass per joint. */
    double *w = self->w, *xc = self->xc, *v = self->v, *u = self->u;
    for (int i = 0; i < n; i++) {
        const double *c = self->jc + (Py_ssize_t)i * N_JOINT_CONSTANTS;
        double l1 = s[i], l2 = s[n + i], l3 = s[2 * n + i], l4 = s[3 * n + i];
        double w1 = q[i] - q_ref[i] - l1;
        double x2d = -c[K1] * w1 + q_ref_dot[i] - c[P1] * l1;
        double x2c = first ? x2d : s[8 * n + i];
        double w2 = qd[i] - x2c - l2;
        double x3d = -self->f1[i] - c[K2] * w2 - w1 + (x2d - x2c) * c[IT2] - c[P2] * l2;
        double x3c = first ? x3d : s[9 * n + i];
        double w3 = qm[i] - x3c - l3;
        double x4d = -c[K3] * w3 - w2 + (x3d - x3c) * c[IT3] - c[P3] * l3;
        double x4c = first ? x4d : s[10 * n + i];
        double w4 = qmd[i] - x4c - l4;
        double v3 = w3 - s[6 * n + i];
        double u_i = -self->f2[i] - c[K4] * w4 - (self->fix_a ? w3 : v3) + (x4d - x4c) * c[IT4] -
                     c[P4] * l4;
        double limit = c[LIMIT];
        double sat_u = u_i > limit ? limit : (u_i < -limit ? -limit : u_i);
        u[i] = u_i;
        held[i] = x2d;
        held[n + i] = x3d;
        held[2 * n + i] = x4d;
        held[3 * n + i] = sat_u - u_i;
        xc[i] = x2c;
        xc[n + i] = x3c;
        xc[2 * n + i] = x4c;
        w[i] = w1;
        w[n + i] = w2;
        w[2 * n + i] = w3;
        w[3 * n + i] = w4;
        v[i] = w1 - s[4 * n + i];
        v[n + i] = w2 - s[5 * n + i];
        v[2 * n + i] = v3;
        v[3 * n + i] = w4 - s[7 * n + i];
    }
    if (first) memcpy(s + C2 * n, xc, sizeof(double) * 3 * n); /* filters start at their inputs */
    memcpy(self->v2, v + n, sizeof(double) * n);
    memcpy(self->v4, v + 3 * n, sizeof(double) * n);
    memcpy(self->q_ref, q_ref, sizeof(double) * n);
    memcpy(self->q, q, sizeof(double) * n);
    return list_of(u, n);
}

/* sqrt of the sum of squares, left to right from 0.0 (core.py: _norm) */
static double norm(const double *row, int size) {
    double acc = 0.0;
    for (int k = 0; k < size; k++) acc += row[k] * row[k];
    return sqrt(acc);
}

/* log_values() -> [q_d, e = q - q_d, lambda1, v1, |theta1|, |theta2|] of the last step (6 n values). */
static PyObject *kernel_log_values(Kernel *self, PyObject *Py_UNUSED(ignored)) {
    int n = self->n, size = self->size;
    PyObject *list = PyList_New(6 * n);
    if (list == NULL) return NULL;
    for (int i = 0; i < n; i++) {
        PyList_SET_ITEM(list, i, PyFloat_FromDouble(self->q_ref[i]));
        PyList_SET_ITEM(list, n + i, PyFloat_FromDouble(self->q[i] - self->q_ref[i]));
        PyList_SET_ITEM(list, 2 * n + i, PyFloat_FromDouble(self->state[L1 * n + i]));
        PyList_SET_ITEM(list, 3 * n + i, PyFloat_FromDouble(self->v[i]));
        PyList_SET_ITEM(list, 4 * n + i, PyFloat_FromDouble(norm(self->theta1 + (Py_ssize_t)i * size, size)));
        PyList_SET_ITEM(list, 5 * n + i, PyFloat_FromDouble(norm(self->theta2 + (Py_ssize_t)i * size, size)));
    }
    for (int i = 0; i < 6 * n; i++)
        if (PyList_GET_ITEM(list, i) == NULL) {
            Py_DECREF(list);
            return NULL;
        }
    return list;
}

/* theta() -> (theta1 rows, theta2 rows): one list of weights per joint each. */
static PyObject *kernel_theta(Kernel *self, PyObject *Py_UNUSED(ignored)) {
    PyObject *t1 = rows_of(self->theta1, self->n, self->size);
    PyObject *t2 = t1 ? rows_of(self->theta2, self->n, self->size) : NULL;
    if (t2 == NULL) {
        Py_XDECREF(t1);
        return NULL;
    }
    return Py_BuildValue("(NN)", t1, t2);
}

/* snapshot() -> dict of the last step's signals as flat lists (the diagnostics, built on access). */
static PyObject *kernel_snapshot(Kernel *self, PyObject *Py_UNUSED(ignored)) {
    int n = self->n;
    return Py_BuildValue("{sNsNsNsNsNsNsNsNsNsN}", "q", list_of(self->q, n), "state", list_of(self->state, N_STATE_BLOCKS * n),
                         "held", list_of(self->held, N_INPUT_BLOCKS * n), "u", list_of(self->u, n),
                         "f1_hat", list_of(self->f1, n), "f2_hat", list_of(self->f2, n), "w",
                         list_of(self->w, 4 * n), "x_c", list_of(self->xc, 3 * n), "v",
                         list_of(self->v, 4 * n), "phi", rows_of(self->phi, n, self->size));
}

static PyMethodDef kernel_methods[] = {
    {"step", (PyCFunction)(void (*)(void))kernel_step, METH_FASTCALL,
     "step(first, q, qd, qm, qmd, tau_applied, q_ref, q_ref_dot) -> list u, or None (bad input)"},
    {"set_interval", (PyCFunction)kernel_set_interval, METH_VARARGS,
     "set_interval(row_start, cols, vals, a1, c1, a2, c2)"},
    {"reset", (PyCFunction)kernel_reset, METH_NOARGS, "back to the state before the first step"},
    {"log_values", (PyCFunction)kernel_log_values, METH_NOARGS,
     "[q_d, e, lambda1, v1, |theta1|, |theta2|] of the last step"},
    {"theta", (PyCFunction)kernel_theta, METH_NOARGS, "(theta1 rows, theta2 rows)"},
    {"snapshot", (PyCFunction)kernel_snapshot, METH_NOARGS, "the last step's signals"},
    {"__deepcopy__", (PyCFunction)(void (*)(void))kernel_clone, METH_FASTCALL, "an independent copy"},
    {"__copy__", (PyCFunction)(void (*)(void))kernel_clone, METH_FASTCALL, "an independent copy"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject KernelType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "controller._native.BssUnitGainKernel",
    .tp_basicsize = sizeof(Kernel),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The BSS controller step with unit input gains (see controller/core.py).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)kernel_init,
    .tp_dealloc = (destructor)kernel_dealloc,
    .tp_methods = kernel_methods,
};

/* HarmonicPlan(plan): HarmonicSignal's order-0 plan (per joint, (gain, omega, phase, shift) per
   term) as doubles; scaled(t, factors, scale) is HarmonicSignal.scaled_values: per joint
   factors[i] * (sum of gain * sin(omega * t + phase + shift)) * scale, in the same order of
   operations (the drive's disturbance each cycle: ~8 sines in Python's loop cost ~2 µs). */
#define HARMONIC_MAX_TERMS 256
typedef struct {
    PyObject_HEAD
    int n_joint;
    int *first; /* n_joint + 1 offsets into terms */
    double (*terms)[4];
} HarmonicPlan;

static void harmonic_dealloc(HarmonicPlan *self) {
    PyMem_Free(self->first);
    PyMem_Free(self->terms);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int harmonic_init(HarmonicPlan *self, PyObject *args, PyObject *kwds) {
    (void)kwds;
    PyObject *plan;
    if (!PyArg_ParseTuple(args, "O", &plan)) return -1;
    PyObject *joints = PySequence_Fast(plan, "plan: a sequence of joints");
    if (joints == NULL) return -1;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(joints), total = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        Py_ssize_t count = PySequence_Size(PySequence_Fast_GET_ITEM(joints, i));
        if (count < 0) {
            Py_DECREF(joints);
            return -1;
        }
        total += count;
    }
    if (total > HARMONIC_MAX_TERMS || n > HARMONIC_MAX_TERMS) {
        Py_DECREF(joints);
        PyErr_SetString(PyExc_ValueError, "plan: at most 256 joints and terms");
        return -1;
    }
    PyMem_Free(self->first);
    PyMem_Free(self->terms);
    self->first = PyMem_Calloc((size_t)n + 1, sizeof(int));
    self->terms = PyMem_Calloc((size_t)total + 1, sizeof(double[4]));
    if (self->first == NULL || self->terms == NULL) {
        Py_DECREF(joints);
        PyErr_NoMemory();
        return -1;
    }
    self->n_joint = (int)n;
    int at = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        self->first[i] = at;
        PyObject *terms = PySequence_Fast(PySequence_Fast_GET_ITEM(joints, i), "plan: terms");
        if (terms == NULL) {
            Py_DECREF(joints);
            return -1;
        }
        for (Py_ssize_t j = 0; j < PySequence_Fast_GET_SIZE(terms); j++, at++) {
            double *t = self->terms[at];
            if (!PyArg_ParseTuple(PySequence_Fast_GET_ITEM(terms, j), "dddd", &t[0], &t[1], &t[2], &t[3])) {
                Py_DECREF(terms);
                Py_DECREF(joints);
                return -1;
            }
        }
        Py_DECREF(terms);
    }
    self->first[n] = at;
    Py_DECREF(joints);
    return 0;
}

static PyObject *harmonic_scaled(HarmonicPlan *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "scaled: expected (t, factors, scale)");
        return NULL;
    }
    double t = PyFloat_AsDouble(args[0]), scale = PyFloat_AsDouble(args[2]);
    if (PyErr_Occurred()) return NULL;
    PyObject *factors = PySequence_Fast(args[1], "factors");
    if (factors == NULL) return NULL;
    if (PySequence_Fast_GET_SIZE(factors) < self->n_joint) {
        Py_DECREF(factors);
        PyErr_SetString(PyExc_ValueError, "scaled: a factor per joint");
        return NULL;
    }
    PyObject *out = PyList_New(self->n_joint);
    for (int i = 0; out != NULL && i < self->n_joint; i++) {
        double acc = 0.0;
        for (int k = self->first[i]; k < self->first[i + 1]; k++) {
            const double *h = self->terms[k];
            acc += h[0] * sin(h[1] * t + h[2] + h[3]);
        }
        double factor = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(factors, i));
        PyObject *item = (factor == -1.0 && PyErr_Occurred()) ? NULL : PyFloat_FromDouble(factor * acc * scale);
        if (item == NULL) {
            Py_CLEAR(out);
            break;
        }
        PyList_SET_ITEM(out, i, item);
    }
    Py_DECREF(factors);
    return out;
}

static PyMethodDef harmonic_methods[] = {
    {"scaled", (PyCFunction)(void (*)(void))harmonic_scaled, METH_FASTCALL,
     "scaled(t, factors, scale) -> HarmonicSignal.scaled_values(t, factors, scale)"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject HarmonicPlanType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "controller._native.HarmonicPlan",
    .tp_basicsize = sizeof(HarmonicPlan),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "A HarmonicSignal's sums of sines, compiled (see controller/signals.py).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)harmonic_init,
    .tp_dealloc = (destructor)harmonic_dealloc,
    .tp_methods = harmonic_methods,
};

static struct PyModuleDef native_module = {
    PyModuleDef_HEAD_INIT, .m_name = "controller._native",
    .m_doc = "Compiled BSS controller step (bit-identical to the Python path).", .m_size = -1,
};

PyMODINIT_FUNC PyInit__native(void) {
    if (PyType_Ready(&KernelType) < 0 || PyType_Ready(&HarmonicPlanType) < 0) return NULL;
    PyObject *module = PyModule_Create(&native_module);
    if (module == NULL) return NULL;
    Py_INCREF(&KernelType);
    if (PyModule_AddObject(module, "BssUnitGainKernel", (PyObject *)&KernelType) < 0) {
        Py_DECREF(&KernelType);
        Py_DECREF(module);
        return NULL;
    }
    Py_INCREF(&HarmonicPlanType);
    if (PyModule_AddObject(module, "HarmonicPlan", (PyObject *)&HarmonicPlanType) < 0) {
        Py_DECREF(&HarmonicPlanType);
        Py_DECREF(module);
        return NULL;
    }
    return module;
}
