/* The drive protocols' per-cycle exchange, compiled: drivers._drives (drivers/mit.py, drivers/odrive.py,
 * hil/drive_loop.py).
 *
 * Why C: a 1 kHz cycle of the 7-DOF arm on MIT motors over four buses, or ODrive axes over three,
 * spends its drive I/O in Python function calls: a command_frames per bus, a feed per reply and a
 * loop per batch. The Python of those paths is as lean as Python gets (precomputed frame heads, a
 * binary search for the torque's staircase, decode tables); here each bus's commands and each
 * received batch are one call.
 *
 * The Python stays the reference and the fallback: drivers.mit's MitProtocol.command_frames and
 * its fast feeds (_fast_feed), drivers.odrive's OdriveProtocol.command_frames and
 * _estimates_feed, hil.drive_loop's DriveLoop._take. The tests hold every byte and every float
 * here to theirs, bit for bit (this file is compiled without contraction of a * b + c into an FMA,
 * so each double operation is the one Python does, in its order).
 *
 * Only the common path is here. An encoder gives None for a torque that is not a finite Python
 * float (or that float32 cannot hold), and its caller runs the reference, which raises or encodes
 * what this does not take; a feed hands any frame it does not take as it comes (wrong length, a
 * register read outstanding, an unawaited reply, a changed error code, a pending special frame, a
 * data object that is not bytes or bytearray) to the protocol's own ``feed``, exactly as the
 * Python fast feed does. No I/O, no lock.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>

static PyObject *s_is_error_frame, *s_arbitration_id, *s_data, *s_timestamp, *s_reading_registers, *s_est_t;

/* A writable 1-D float64 buffer of at least n items (a numpy array's), its pointer. */
static double *
get_doubles(PyObject *obj, Py_buffer *view, Py_ssize_t n, const char *what)
{
    if (PyObject_GetBuffer(obj, view, PyBUF_WRITABLE | PyBUF_FORMAT | PyBUF_C_CONTIGUOUS) < 0)
        return NULL;
    if (view->itemsize != 8 || view->format == NULL || strcmp(view->format, "d") != 0 || view->ndim != 1 ||
        view->shape[0] < n) {
        PyBuffer_Release(view);
        view->obj = NULL;
        PyErr_Format(PyExc_ValueError, "%s: a contiguous float64 array of at least %zd items", what, n);
        return NULL;
    }
    return (double *)view->buf;
}

static int
check_list(PyObject *obj, Py_ssize_t n, const char *what)
{
    if (!PyList_CheckExact(obj) || PyList_GET_SIZE(obj) < n) {
        PyErr_Format(PyExc_TypeError, "%s: a list of at least %zd items", what, n);
        return -1;
    }
    return 0;
}

/* (data bytes, length) of a frame's data when it is bytes or a bytearray, else NULL. */
static inline const uint8_t *
frame_bytes(PyObject *data, Py_ssize_t *n)
{
    if (PyBytes_CheckExact(data)) {
        *n = PyBytes_GET_SIZE(data);
        return (const uint8_t *)PyBytes_AS_STRING(data);
    }
    if (PyByteArray_CheckExact(data)) {
        *n = PyByteArray_GET_SIZE(data);
        return (const uint8_t *)PyByteArray_AS_STRING(data);
    }
    return NULL;
}

static inline void
list_set(PyObject *list, Py_ssize_t i, PyObject *v)
{
    PyObject *old = PyList_GET_ITEM(list, i);
    Py_INCREF(v);
    PyList_SET_ITEM(list, i, v);
    Py_DECREF(old);
}

/* The float32 a double rounds to, as a double (struct.pack('<f') then unpack: a C cast). */
static inline double
f32(double x)
{
    return (double)(float)x;
}

/* === MIT commands ============================================================================= */
typedef struct {
    PyObject *ident; /* the command's CAN ID */
    uint8_t head[6]; /* bytes 0-5 of the pure-torque command */
    uint8_t last;    /* byte 6's high nibble */
    double sign, g, t_max;
    float *steps; /* torque_steps(t_max): 4095 float32, ascending */
    Py_ssize_t n_steps;
} MitJoint;

typedef struct {
    PyObject_HEAD
    Py_ssize_t n;
    MitJoint *j;
} MitEncoder;

static void
MitEncoder_free_joints(MitEncoder *self)
{
    if (self->j != NULL) {
        for (Py_ssize_t k = 0; k < self->n; k++) {
            Py_XDECREF(self->j[k].ident);
            PyMem_Free(self->j[k].steps);
        }
        PyMem_Free(self->j);
        self->j = NULL;
    }
    self->n = 0;
}

static void
MitEncoder_dealloc(MitEncoder *self)
{
    MitEncoder_free_joints(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* MitEncoder(joints): each joint (ident, head (6 bytes), last, sign, gear, t_max, steps), the
 * constants of MitProtocol.command_frames (_frame_heads, _to_device, _t_enc). */
static int
MitEncoder_init(MitEncoder *self, PyObject *args, PyObject *kwds)
{
    PyObject *joints;
    if (!PyArg_ParseTuple(args, "O!:MitEncoder", &PyTuple_Type, &joints))
        return -1;
    MitEncoder_free_joints(self);
    Py_ssize_t n = PyTuple_GET_SIZE(joints);
    self->j = PyMem_Calloc(n > 0 ? n : 1, sizeof(MitJoint));
    if (self->j == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    self->n = n;
    for (Py_ssize_t k = 0; k < n; k++) {
        MitJoint *J = &self->j[k];
        PyObject *ident, *head, *steps;
        int last;
        if (!PyArg_ParseTuple(PyTuple_GET_ITEM(joints, k), "O!SidddO!:MitEncoder joint", &PyLong_Type, &ident,
                              &head, &last, &J->sign, &J->g, &J->t_max, &PyList_Type, &steps))
            return -1;
        if (PyBytes_GET_SIZE(head) != 6 || last < 0 || last > 0xF0 || (last & 0xF)) {
            PyErr_SetString(PyExc_ValueError, "MitEncoder: a head of 6 bytes and byte 6's high nibble");
            return -1;
        }
        Py_INCREF(ident);
        J->ident = ident;
        memcpy(J->head, PyBytes_AS_STRING(head), 6);
        J->last = (uint8_t)last;
        J->n_steps = PyList_GET_SIZE(steps);
        J->steps = PyMem_Malloc((J->n_steps > 0 ? J->n_steps : 1) * sizeof(float));
        if (J->steps == NULL) {
            PyErr_NoMemory();
            return -1;
        }
        for (Py_ssize_t s = 0; s < J->n_steps; s++) {
            double v = PyFloat_AsDouble(PyList_GET_ITEM(steps, s));
            if (v == -1.0 && PyErr_Occurred())
                return -1;
            if ((double)(float)v != v || (s > 0 && !((float)v >= J->steps[s - 1]))) {
                PyErr_SetString(PyExc_ValueError, "MitEncoder: the steps are float32 values in ascending order");
                return -1;
            }
            J->steps[s] = (float)v;
        }
        if (J->n_steps > 4095) {
            PyErr_SetString(PyExc_ValueError, "MitEncoder: at most 4095 steps (a 12-bit field)");
            return -1;
        }
    }
    return 0;
}

/* bisect_right(steps, x): the count of steps at or below x. */
static inline int
bisect_right_f(const float *a, Py_ssize_t n, float x)
{
    Py_ssize_t lo = 0, hi = n;
    while (lo < hi) {
        Py_ssize_t mid = (lo + hi) >> 1;
        if (x < a[mid])
            hi = mid;
        else
            lo = mid + 1;
    }
    return (int)lo;
}

static PyObject *
frame_pair(PyObject *ident, const uint8_t *bytes, Py_ssize_t n)
{
    PyObject *data = PyBytes_FromStringAndSize((const char *)bytes, n);
    if (data == NULL)
        return NULL;
    PyObject *pair = PyTuple_New(2);
    if (pair == NULL) {
        Py_DECREF(data);
        return NULL;
    }
    Py_INCREF(ident);
    PyTuple_SET_ITEM(pair, 0, ident);
    PyTuple_SET_ITEM(pair, 1, data);
    return pair;
}

/* frames(tau, torque_on): [(id, 8 bytes)] of every joint, as MitProtocol.command_frames encodes
 * them (without its round's bookkeeping); None when a torque is not a finite float. */
static PyObject *
MitEncoder_frames(MitEncoder *self, PyObject *args)
{
    PyObject *tau;
    int on;
    if (!PyArg_ParseTuple(args, "O!p:frames", &PyList_Type, &tau, &on))
        return NULL;
    if (PyList_GET_SIZE(tau) != self->n) {
        PyErr_Format(PyExc_ValueError, "MitEncoder.frames: %zd torques for %zd joints", PyList_GET_SIZE(tau),
                     self->n);
        return NULL;
    }
    for (Py_ssize_t k = 0; k < self->n; k++) {
        PyObject *t = PyList_GET_ITEM(tau, k);
        if (!PyFloat_CheckExact(t) || !isfinite(PyFloat_AS_DOUBLE(t)))
            Py_RETURN_NONE;
    }
    PyObject *out = PyList_New(self->n);
    if (out == NULL)
        return NULL;
    for (Py_ssize_t k = 0; k < self->n; k++) {
        const MitJoint *J = &self->j[k];
        double t = on ? PyFloat_AS_DOUBLE(PyList_GET_ITEM(tau, k)) : 0.0;
        double d = J->sign * t / J->g; /* JointSpec.torque_to_device */
        d = d < -J->t_max ? -J->t_max : d > J->t_max ? J->t_max : d;
        int u = bisect_right_f(J->steps, J->n_steps, (float)d);
        uint8_t b[8];
        memcpy(b, J->head, 6);
        b[6] = (uint8_t)(J->last | (u >> 8));
        b[7] = (uint8_t)(u & 0xFF);
        PyObject *pair = frame_pair(J->ident, b, 8);
        if (pair == NULL) {
            Py_DECREF(out);
            return NULL;
        }
        PyList_SET_ITEM(out, k, pair);
    }
    return out;
}

static PyMethodDef MitEncoder_methods[] = {
    {"frames", (PyCFunction)MitEncoder_frames, METH_VARARGS,
     "frames(tau, torque_on): MitProtocol.command_frames' frames, or None for a torque not a finite float."},
    {NULL},
};

static PyTypeObject MitEncoderType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "drivers._drives.MitEncoder",
    .tp_doc = PyDoc_STR("MitEncoder(joints): the pure-torque MIT commands of one bus's joints."),
    .tp_basicsize = sizeof(MitEncoder),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)MitEncoder_init,
    .tp_dealloc = (destructor)MitEncoder_dealloc,
    .tp_methods = MitEncoder_methods,
};

/* === ODrive commands =========================================================================== */
typedef struct {
    PyObject_HEAD
    Py_ssize_t n;
    PyObject **ids;
    double *sign, *g;
} OdriveEncoder;

static void
OdriveEncoder_free(OdriveEncoder *self)
{
    if (self->ids != NULL)
        for (Py_ssize_t k = 0; k < self->n; k++)
            Py_XDECREF(self->ids[k]);
    PyMem_Free(self->ids);
    PyMem_Free(self->sign);
    PyMem_Free(self->g);
    self->ids = NULL;
    self->sign = self->g = NULL;
    self->n = 0;
}

static void
OdriveEncoder_dealloc(OdriveEncoder *self)
{
    OdriveEncoder_free(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* OdriveEncoder(joints): each axis (Set_Input_Torque's ID, sign, gear). */
static int
OdriveEncoder_init(OdriveEncoder *self, PyObject *args, PyObject *kwds)
{
    PyObject *joints;
    if (!PyArg_ParseTuple(args, "O!:OdriveEncoder", &PyTuple_Type, &joints))
        return -1;
    OdriveEncoder_free(self);
    Py_ssize_t n = PyTuple_GET_SIZE(joints), m = n > 0 ? n : 1;
    self->ids = PyMem_Calloc(m, sizeof(PyObject *));
    self->sign = PyMem_Calloc(m, sizeof(double));
    self->g = PyMem_Calloc(m, sizeof(double));
    if (self->ids == NULL || self->sign == NULL || self->g == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    self->n = n;
    for (Py_ssize_t k = 0; k < n; k++) {
        PyObject *ident;
        if (!PyArg_ParseTuple(PyTuple_GET_ITEM(joints, k), "O!dd:OdriveEncoder axis", &PyLong_Type, &ident,
                              &self->sign[k], &self->g[k]))
            return -1;
        Py_INCREF(ident);
        self->ids[k] = ident;
    }
    return 0;
}

/* frames(tau, torque_on): [(id, float32 LE)] as OdriveProtocol.command_frames; None when a torque
 * is not a finite float, or its device torque does not fit a float32 (struct raises there). */
static PyObject *
OdriveEncoder_frames(OdriveEncoder *self, PyObject *args)
{
    PyObject *tau;
    int on;
    if (!PyArg_ParseTuple(args, "O!p:frames", &PyList_Type, &tau, &on))
        return NULL;
    if (PyList_GET_SIZE(tau) != self->n) {
        PyErr_Format(PyExc_ValueError, "OdriveEncoder.frames: %zd torques for %zd axes", PyList_GET_SIZE(tau),
                     self->n);
        return NULL;
    }
    float v[64], *vals = v;
    if (self->n > 64)
        Py_RETURN_NONE;
    for (Py_ssize_t k = 0; k < self->n; k++) {
        PyObject *t = PyList_GET_ITEM(tau, k);
        if (!PyFloat_CheckExact(t) || !isfinite(PyFloat_AS_DOUBLE(t)))
            Py_RETURN_NONE;
        double d = on ? self->sign[k] * PyFloat_AS_DOUBLE(t) / self->g[k] : 0.0;
        vals[k] = (float)d;
        if (isinf(vals[k]) && !isinf(d))
            Py_RETURN_NONE;
    }
    PyObject *out = PyList_New(self->n);
    if (out == NULL)
        return NULL;
    for (Py_ssize_t k = 0; k < self->n; k++) {
        uint32_t w;
        memcpy(&w, &vals[k], 4);
        uint8_t b[4] = {(uint8_t)w, (uint8_t)(w >> 8), (uint8_t)(w >> 16), (uint8_t)(w >> 24)};
        PyObject *pair = frame_pair(self->ids[k], b, 4);
        if (pair == NULL) {
            Py_DECREF(out);
            return NULL;
        }
        PyList_SET_ITEM(out, k, pair);
    }
    return out;
}

static PyMethodDef OdriveEncoder_methods[] = {
    {"frames", (PyCFunction)OdriveEncoder_frames, METH_VARARGS,
     "frames(tau, torque_on): OdriveProtocol.command_frames' frames, or None where the reference must run."},
    {NULL},
};

static PyTypeObject OdriveEncoderType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "drivers._drives.OdriveEncoder",
    .tp_doc = PyDoc_STR("OdriveEncoder(axes): the Set_Input_Torque frames of one bus's axes."),
    .tp_basicsize = sizeof(OdriveEncoder),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)OdriveEncoder_init,
    .tp_dealloc = (destructor)OdriveEncoder_dealloc,
    .tp_methods = OdriveEncoder_methods,
};

/* === MIT replies ================================================================================ */
enum { L_AWAITING, L_FRESH, L_STATUS, L_LAST_RX, L_LAST_ERROR, L_PENDING, L_STATE, L_STEADY, N_LISTS };
enum { A_Q, A_DQ, A_TAU, A_TM, A_TD, N_ARRAYS };

typedef struct {
    PyObject_HEAD
    vectorcallfunc vectorcall;
    Py_ssize_t i;
    int damiao, len6, len8, mid;
    double d, g, z;
    PyObject *fid, *proto, *slow, *ok;
    PyObject *ptab, *vtab, *ttab;
    PyObject *lists[N_LISTS];
    Py_buffer views[N_ARRAYS];
    double *arr[N_ARRAYS];
} MitFeed;

static void
MitFeed_clear(MitFeed *self)
{
    Py_CLEAR(self->fid);
    Py_CLEAR(self->proto);
    Py_CLEAR(self->slow);
    Py_CLEAR(self->ok);
    Py_CLEAR(self->ptab);
    Py_CLEAR(self->vtab);
    Py_CLEAR(self->ttab);
    for (int k = 0; k < N_LISTS; k++)
        Py_CLEAR(self->lists[k]);
    for (int k = 0; k < N_ARRAYS; k++) {
        if (self->views[k].obj != NULL)
            PyBuffer_Release(&self->views[k]);
        self->views[k].obj = NULL;
        self->arr[k] = NULL;
    }
}

static void
MitFeed_dealloc(MitFeed *self)
{
    MitFeed_clear(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyObject *MitFeed_vectorcall(PyObject *callable, PyObject *const *args, size_t nargsf, PyObject *kwnames);

static int
check_table(PyObject *t, Py_ssize_t n, const char *what)
{
    if (!PyTuple_CheckExact(t) || PyTuple_GET_SIZE(t) != n) {
        PyErr_Format(PyExc_ValueError, "MitFeed: the %s table is a tuple of %zd floats", what, n);
        return -1;
    }
    for (Py_ssize_t k = 0; k < n; k++)
        if (!PyFloat_CheckExact(PyTuple_GET_ITEM(t, k))) {
            PyErr_Format(PyExc_ValueError, "MitFeed: the %s table is a tuple of %zd floats", what, n);
            return -1;
        }
    return 0;
}

/* MitFeed(proto, i, fid, damiao, lengths, mid, tables (p, v, t), units (d, g, z), lists, arrays, ok):
 * MitProtocol._fast_feed(i, fid)'s feed_joint. lists: (awaiting, fresh, status, last_rx_s,
 * last_error, pending_special, state, steady), the protocol's own; arrays: (q, dq, tau, t_motor,
 * t_driver). */
static int
MitFeed_init(MitFeed *self, PyObject *args, PyObject *kwds)
{
    PyObject *proto, *fid, *lengths, *lists, *arrays, *ok, *ptab, *vtab, *ttab;
    Py_ssize_t i;
    int damiao, mid;
    double d, g, z;
    if (!PyArg_ParseTuple(args, "OnO!pO!i(OOO)(ddd)O!O!O:MitFeed", &proto, &i, &PyLong_Type, &fid, &damiao,
                          &PyTuple_Type, &lengths, &mid, &ptab, &vtab, &ttab, &d, &g, &z, &PyTuple_Type, &lists,
                          &PyTuple_Type, &arrays, &ok))
        return -1;
    MitFeed_clear(self);
    if (PyTuple_GET_SIZE(lists) != N_LISTS || PyTuple_GET_SIZE(arrays) != N_ARRAYS || i < 0) {
        PyErr_SetString(PyExc_ValueError, "MitFeed: 8 lists, 5 arrays and a joint index");
        return -1;
    }
    if (check_table(ptab, 1 << 16, "p") < 0 || check_table(vtab, 1 << 12, "v") < 0 ||
        check_table(ttab, 1 << 12, "t") < 0)
        return -1;
    self->len6 = self->len8 = 0;
    for (Py_ssize_t k = 0; k < PyTuple_GET_SIZE(lengths); k++) {
        long n = PyLong_AsLong(PyTuple_GET_ITEM(lengths, k));
        if (n == 6)
            self->len6 = 1;
        else if (n == 8)
            self->len8 = 1;
        else {
            if (!PyErr_Occurred())
                PyErr_SetString(PyExc_ValueError, "MitFeed: reply lengths are 6 or 8");
            return -1;
        }
    }
    for (int k = 0; k < N_LISTS; k++) {
        if (check_list(PyTuple_GET_ITEM(lists, k), i + 1, "MitFeed's lists") < 0)
            return -1;
        Py_INCREF(PyTuple_GET_ITEM(lists, k));
        self->lists[k] = PyTuple_GET_ITEM(lists, k);
    }
    for (int k = 0; k < N_ARRAYS; k++) {
        self->arr[k] = get_doubles(PyTuple_GET_ITEM(arrays, k), &self->views[k], i + 1, "MitFeed's arrays");
        if (self->arr[k] == NULL)
            return -1;
    }
    self->slow = PyObject_GetAttrString(proto, "feed");
    if (self->slow == NULL)
        return -1;
    self->i = i;
    self->damiao = damiao;
    self->mid = mid;
    self->d = d;
    self->g = g;
    self->z = z;
    Py_INCREF(proto);
    self->proto = proto;
    Py_INCREF(fid);
    self->fid = fid;
    Py_INCREF(ok);
    self->ok = ok;
    Py_INCREF(ptab);
    self->ptab = ptab;
    Py_INCREF(vtab);
    self->vtab = vtab;
    Py_INCREF(ttab);
    self->ttab = ttab;
    self->vectorcall = MitFeed_vectorcall;
    return 0;
}

static inline PyObject *
call_slow(PyObject *slow, PyObject *fid, PyObject *data, PyObject *t_s)
{
    PyObject *a[3] = {fid, data, t_s};
    return PyObject_Vectorcall(slow, a, 3, NULL);
}

#define TAB(t, k) PyFloat_AS_DOUBLE(PyTuple_GET_ITEM((t), (k)))

/* feed_joint(data, t_s), in C. */
static PyObject *
MitFeed_take(MitFeed *self, PyObject *data, PyObject *t_s)
{
    Py_ssize_t n, i = self->i;
    const uint8_t *b = frame_bytes(data, &n);
    if (b == NULL || !((n == 6 && self->len6) || (n == 8 && self->len8)))
        return call_slow(self->slow, self->fid, data, t_s);
    PyObject **L = self->lists;
    PyObject *reading = PyObject_GetAttr(self->proto, s_reading_registers);
    if (reading == NULL)
        return NULL;
    int r = PyObject_IsTrue(reading);
    Py_DECREF(reading);
    if (r < 0)
        return NULL;
    if (r)
        return call_slow(self->slow, self->fid, data, t_s);
    r = PyObject_IsTrue(PyList_GET_ITEM(L[L_AWAITING], i));
    if (r < 0)
        return NULL;
    if (!r)
        return call_slow(self->slow, self->fid, data, t_s);
    long error;
    if (self->damiao) {
        if ((b[0] & 0xF) != self->mid)
            return call_slow(self->slow, self->fid, data, t_s);
        error = b[0] >> 4;
    } else
        error = n == 8 ? b[7] : 0;
    PyObject *last = PyList_GET_ITEM(L[L_LAST_ERROR], i);
    int overflow = 0;
    long last_error = PyLong_Check(last) ? PyLong_AsLongAndOverflow(last, &overflow) : -2;
    if (last_error == -1 && PyErr_Occurred())
        return NULL;
    if (!PyLong_Check(last) || overflow || error != last_error || PyList_GET_ITEM(L[L_PENDING], i) != Py_None ||
        PyList_GET_ITEM(L[L_STATE], i) != PyList_GET_ITEM(L[L_STEADY], i))
        return call_slow(self->slow, self->fid, data, t_s);
    list_set(L[L_AWAITING], i, Py_False);
    /* (feed's conversions, JointSpec's written out: the same floats) */
    self->arr[A_Q][i] = self->d * (TAB(self->ptab, (b[1] << 8) | b[2]) / self->g - self->z);
    self->arr[A_DQ][i] = self->d * TAB(self->vtab, (b[3] << 4) | (b[4] >> 4)) / self->g;
    self->arr[A_TAU][i] = self->d * TAB(self->ttab, ((b[4] & 0xF) << 8) | b[5]) * self->g;
    if (self->damiao) {
        self->arr[A_TM][i] = (double)b[7];
        self->arr[A_TD][i] = (double)b[6];
    } else if (n == 8)
        self->arr[A_TM][i] = (double)b[6];
    list_set(L[L_LAST_RX], i, t_s);
    list_set(L[L_FRESH], i, Py_True);
    list_set(L[L_STATUS], i, self->ok);
    Py_INCREF(self->ok);
    return self->ok;
}

static int
two_args(const char *who, PyObject *const *args, size_t nargsf, PyObject *kwnames)
{
    if (PyVectorcall_NARGS(nargsf) != 2 || (kwnames != NULL && PyTuple_GET_SIZE(kwnames))) {
        PyErr_Format(PyExc_TypeError, "%s(data, t_s): two positional arguments", who);
        return -1;
    }
    return 0;
}

static PyObject *
MitFeed_vectorcall(PyObject *callable, PyObject *const *args, size_t nargsf, PyObject *kwnames)
{
    if (two_args("MitFeed", args, nargsf, kwnames) < 0)
        return NULL;
    return MitFeed_take((MitFeed *)callable, args[0], args[1]);
}

static PyTypeObject MitFeedType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "drivers._drives.MitFeed",
    .tp_doc = PyDoc_STR("MitFeed(...)(data, t_s): one MIT joint's reply feed (MitProtocol._fast_feed)."),
    .tp_basicsize = sizeof(MitFeed),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_VECTORCALL,
    .tp_vectorcall_offset = offsetof(MitFeed, vectorcall),
    .tp_call = PyVectorcall_Call,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)MitFeed_init,
    .tp_dealloc = (destructor)MitFeed_dealloc,
};

/* === ODrive encoder estimates =================================================================== */
typedef struct {
    PyObject_HEAD
    vectorcallfunc vectorcall;
    Py_ssize_t i;
    double d, g, z, two_pi;
    PyObject *fid, *axis, *slow, *ok;
    Py_buffer views[2];
    double *q, *dq;
} OdriveFeed;

static void
OdriveFeed_clear(OdriveFeed *self)
{
    Py_CLEAR(self->fid);
    Py_CLEAR(self->axis);
    Py_CLEAR(self->slow);
    Py_CLEAR(self->ok);
    for (int k = 0; k < 2; k++) {
        if (self->views[k].obj != NULL)
            PyBuffer_Release(&self->views[k]);
        self->views[k].obj = NULL;
    }
    self->q = self->dq = NULL;
}

static void
OdriveFeed_dealloc(OdriveFeed *self)
{
    OdriveFeed_clear(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyObject *OdriveFeed_vectorcall(PyObject *callable, PyObject *const *args, size_t nargsf, PyObject *kwnames);

/* OdriveFeed(slow, i, fid, q, dq, axis, (d, g, z), two_pi, ok): OdriveProtocol._estimates_feed. */
static int
OdriveFeed_init(OdriveFeed *self, PyObject *args, PyObject *kwds)
{
    PyObject *slow, *fid, *q, *dq, *axis, *ok;
    Py_ssize_t i;
    if (!PyArg_ParseTuple(args, "OnO!OOO(ddd)dO:OdriveFeed", &slow, &i, &PyLong_Type, &fid, &q, &dq, &axis,
                          &self->d, &self->g, &self->z, &self->two_pi, &ok))
        return -1;
    OdriveFeed_clear(self);
    if (i < 0) {
        PyErr_SetString(PyExc_ValueError, "OdriveFeed: a joint index >= 0");
        return -1;
    }
    self->q = get_doubles(q, &self->views[0], i + 1, "OdriveFeed's q");
    if (self->q == NULL)
        return -1;
    self->dq = get_doubles(dq, &self->views[1], i + 1, "OdriveFeed's dq");
    if (self->dq == NULL)
        return -1;
    self->i = i;
    Py_INCREF(slow);
    self->slow = slow;
    Py_INCREF(fid);
    self->fid = fid;
    Py_INCREF(axis);
    self->axis = axis;
    Py_INCREF(ok);
    self->ok = ok;
    self->vectorcall = OdriveFeed_vectorcall;
    return 0;
}

static inline float
le_f32(const uint8_t *b)
{
    uint32_t w = (uint32_t)b[0] | (uint32_t)b[1] << 8 | (uint32_t)b[2] << 16 | (uint32_t)b[3] << 24;
    float f;
    memcpy(&f, &w, 4);
    return f;
}

static PyObject *
OdriveFeed_take(OdriveFeed *self, PyObject *data, PyObject *t_s)
{
    Py_ssize_t n;
    const uint8_t *b = frame_bytes(data, &n);
    if (b == NULL || n != 8)
        return call_slow(self->slow, self->fid, data, t_s);
    double x = le_f32(b), y = le_f32(b + 4);
    if (!(isfinite(x) && isfinite(y)))
        return call_slow(self->slow, self->fid, data, t_s);
    self->q[self->i] = self->d * (x * self->two_pi / self->g - self->z);
    self->dq[self->i] = self->d * (y * self->two_pi) / self->g;
    if (PyObject_SetAttr(self->axis, s_est_t, t_s) < 0)
        return NULL;
    Py_INCREF(self->ok);
    return self->ok;
}

static PyObject *
OdriveFeed_vectorcall(PyObject *callable, PyObject *const *args, size_t nargsf, PyObject *kwnames)
{
    if (two_args("OdriveFeed", args, nargsf, kwnames) < 0)
        return NULL;
    return OdriveFeed_take((OdriveFeed *)callable, args[0], args[1]);
}

static PyTypeObject OdriveFeedType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "drivers._drives.OdriveFeed",
    .tp_doc = PyDoc_STR("OdriveFeed(...)(data, t_s): one axis's Get_Encoder_Estimates feed "
                        "(OdriveProtocol._estimates_feed)."),
    .tp_basicsize = sizeof(OdriveFeed),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_VECTORCALL,
    .tp_vectorcall_offset = offsetof(OdriveFeed, vectorcall),
    .tp_call = PyVectorcall_Call,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)OdriveFeed_init,
    .tp_dealloc = (destructor)OdriveFeed_dealloc,
};

/* === a bus's batch ============================================================================= */
/* take(route, msgs, t_twins, ok): DriveLoop._take's common batch. Each frame, in order, fed to the
 * feed route maps its ID to (msg.data, t_twins, or msg.timestamp when t_twins is None), until one
 * is an error frame or of an ID route does not map (verdict None) or its feed does not answer ok.
 * None: every frame taken ok; else (index, verdict) of the frame that stopped it. */
static PyObject *
drives_take(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 4 || !PyDict_CheckExact(args[0])) {
        PyErr_SetString(PyExc_TypeError, "take(route: dict, msgs, t_twins, ok)");
        return NULL;
    }
    PyObject *route = args[0], *t_twins = args[2], *ok = args[3];
    PyObject *seq = PySequence_Fast(args[1], "take: msgs is a sequence");
    if (seq == NULL)
        return NULL;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(seq);
    PyObject *const *items = PySequence_Fast_ITEMS(seq);
    for (Py_ssize_t k = 0; k < n; k++) {
        PyObject *msg = items[k], *feed = NULL;
        PyObject *err = PyObject_GetAttr(msg, s_is_error_frame);
        if (err == NULL)
            goto fail;
        int is_err = PyObject_IsTrue(err);
        Py_DECREF(err);
        if (is_err < 0)
            goto fail;
        if (!is_err) {
            PyObject *fid = PyObject_GetAttr(msg, s_arbitration_id);
            if (fid == NULL)
                goto fail;
            feed = PyDict_GetItemWithError(route, fid); /* (borrowed) */
            Py_DECREF(fid);
            if (feed == NULL && PyErr_Occurred())
                goto fail;
        }
        if (feed == NULL || feed == Py_None) {
            Py_DECREF(seq);
            return Py_BuildValue("(nO)", k, Py_None);
        }
        Py_INCREF(feed); /* (a feed may change the route) */
        PyObject *data = PyObject_GetAttr(msg, s_data);
        PyObject *t = t_twins == Py_None ? PyObject_GetAttr(msg, s_timestamp) : (Py_INCREF(t_twins), t_twins);
        PyObject *v = NULL;
        if (data != NULL && t != NULL) {
            if (Py_IS_TYPE(feed, &MitFeedType))
                v = MitFeed_take((MitFeed *)feed, data, t);
            else if (Py_IS_TYPE(feed, &OdriveFeedType))
                v = OdriveFeed_take((OdriveFeed *)feed, data, t);
            else {
                PyObject *a[2] = {data, t};
                v = PyObject_Vectorcall(feed, a, 2, NULL);
            }
        }
        Py_DECREF(feed);
        Py_XDECREF(data);
        Py_XDECREF(t);
        if (v == NULL)
            goto fail;
        if (v != ok) {
            PyObject *out = Py_BuildValue("(nN)", k, v);
            Py_DECREF(seq);
            return out;
        }
        Py_DECREF(v);
    }
    Py_DECREF(seq);
    Py_RETURN_NONE;
fail:
    Py_DECREF(seq);
    return NULL;
}

/* === MIT finish ================================================================================ */
/* mit_round(state, fault, vendor_fault, fresh, status, last_rx_s, now_s, good): the fields of
 * MitProtocol.finish's DriveReplies that are not arrays nor counts: (tuple(state), tuple(fault),
 * tuple(vendor_fault), fresh, status, ages, missing), fresh, status and missing those of ``good``
 * (the good cycle's, made once) when no joint's fresh is False, else tuple(fresh),
 * tuple(status), fresh.count(False); ages (now_s - t for t in last_rx_s). */
static PyObject *
drives_mit_round(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 8) {
        PyErr_SetString(PyExc_TypeError, "mit_round(state, fault, vendor_fault, fresh, status, last_rx_s, now_s, good)");
        return NULL;
    }
    for (int k = 0; k < 6; k++)
        if (check_list(args[k], 0, "mit_round's lists") < 0)
            return NULL;
    PyObject *fresh = args[3], *good = args[7];
    int now_float = PyFloat_CheckExact(args[6]);
    double now = now_float ? PyFloat_AS_DOUBLE(args[6]) : 0.0;
    if (!PyTuple_CheckExact(good) || PyTuple_GET_SIZE(good) != 3) {
        PyErr_SetString(PyExc_TypeError, "mit_round: good is (fresh, status, missing)");
        return NULL;
    }
    Py_ssize_t n = PyList_GET_SIZE(args[5]), missing = 0;
    for (Py_ssize_t k = 0; k < PyList_GET_SIZE(fresh); k++) { /* fresh.count(False): == False */
        int eq = PyObject_RichCompareBool(PyList_GET_ITEM(fresh, k), Py_False, Py_EQ);
        if (eq < 0)
            return NULL;
        missing += eq;
    }
    PyObject *ages = PyTuple_New(n);
    if (ages == NULL)
        return NULL;
    for (Py_ssize_t k = 0; k < n; k++) {
        PyObject *t = PyList_GET_ITEM(args[5], k), *a;
        if (now_float && PyFloat_CheckExact(t))
            a = PyFloat_FromDouble(now - PyFloat_AS_DOUBLE(t));
        else
            a = PyNumber_Subtract(args[6], t);
        if (a == NULL) {
            Py_DECREF(ages);
            return NULL;
        }
        PyTuple_SET_ITEM(ages, k, a);
    }
    PyObject *st = PyList_AsTuple(args[0]), *fa = PyList_AsTuple(args[1]), *ve = PyList_AsTuple(args[2]);
    PyObject *fr = NULL, *ss = NULL, *mi = NULL;
    if (missing) {
        fr = PyList_AsTuple(fresh);
        ss = PyList_AsTuple(args[4]);
        mi = PyLong_FromSsize_t(missing);
    } else {
        fr = PyTuple_GET_ITEM(good, 0);
        ss = PyTuple_GET_ITEM(good, 1);
        mi = PyTuple_GET_ITEM(good, 2);
        Py_INCREF(fr);
        Py_INCREF(ss);
        Py_INCREF(mi);
    }
    if (st == NULL || fa == NULL || ve == NULL || fr == NULL || ss == NULL || mi == NULL) {
        Py_XDECREF(st);
        Py_XDECREF(fa);
        Py_XDECREF(ve);
        Py_XDECREF(fr);
        Py_XDECREF(ss);
        Py_XDECREF(mi);
        Py_DECREF(ages);
        return NULL;
    }
    PyObject *out = PyTuple_New(7);
    if (out == NULL) {
        Py_DECREF(st);
        Py_DECREF(fa);
        Py_DECREF(ve);
        Py_DECREF(fr);
        Py_DECREF(ss);
        Py_DECREF(mi);
        Py_DECREF(ages);
        return NULL;
    }
    PyObject *items[7] = {st, fa, ve, fr, ss, ages, mi};
    for (int k = 0; k < 7; k++)
        PyTuple_SET_ITEM(out, k, items[k]);
    return out;
}

/* --- module ------------------------------------------------------------------------------- */
static PyMethodDef drives_methods[] = {
    {"mit_round", (PyCFunction)(void (*)(void))drives_mit_round, METH_FASTCALL,
     "mit_round(state, fault, vendor_fault, fresh, status, last_rx_s, now_s, good): MitProtocol.finish's "
     "tuples (drivers.mit)."},
    {"take", (PyCFunction)(void (*)(void))drives_take, METH_FASTCALL,
     "take(route, msgs, t_twins, ok): a bus's received batch fed (hil.drive_loop DriveLoop._take); None when "
     "every frame was taken ok, else (index, verdict) of the first that was not."},
    {NULL},
};

static struct PyModuleDef drives_module = {
    PyModuleDef_HEAD_INIT, "drivers._drives",
    "The drive protocols' per-cycle exchange, compiled (drivers.mit, drivers.odrive, hil.drive_loop).", -1,
    drives_methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC
PyInit__drives(void)
{
    PyTypeObject *types[] = {&MitEncoderType, &OdriveEncoderType, &MitFeedType, &OdriveFeedType};
    const char *names[] = {"MitEncoder", "OdriveEncoder", "MitFeed", "OdriveFeed"};
    for (int k = 0; k < 4; k++)
        if (PyType_Ready(types[k]) < 0)
            return NULL;
    struct { PyObject **p; const char *s; } strs[] = {
        {&s_is_error_frame, "is_error_frame"}, {&s_arbitration_id, "arbitration_id"}, {&s_data, "data"},
        {&s_timestamp, "timestamp"}, {&s_reading_registers, "_reading_registers"}, {&s_est_t, "est_t"}};
    for (int k = 0; k < 6; k++)
        if ((*strs[k].p = PyUnicode_InternFromString(strs[k].s)) == NULL)
            return NULL;
    PyObject *m = PyModule_Create(&drives_module);
    if (m == NULL)
        return NULL;
    for (int k = 0; k < 4; k++) {
        Py_INCREF(types[k]);
        if (PyModule_AddObject(m, names[k], (PyObject *)types[k]) < 0) {
            Py_DECREF(types[k]);
            Py_DECREF(m);
            return NULL;
        }
    }
    return m;
}
