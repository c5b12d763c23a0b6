/* The loop's record hand-off into the shared-memory ring, compiled: logs.recorder.RingCursor.
 *
 * Why C: handing a staged cycle record over in Python (pack its header, copy it into the ring,
 * publish the new write position) is ~7k interpreter instructions, ~2.5 us a cycle at the median
 * on the development VMs and 3-5x that at the 99th percentile, against a 10 us target for the
 * whole hand-off. Here it is one call. The logic is the same as the Python fallback
 * (logs.recorder.PyRingCursor), which the tests hold it to byte for byte.
 *
 * A cursor holds the ring's write position (``off`` in the data, ``base`` where the current lap
 * started), ``room_end`` (the offset up to which ``put`` may write without looking at the
 * writer's position: logs.recorder keeps it, -1 while nothing may be written) and ``handed``
 * (records accepted). ``put`` packs the stage's per-cycle header (logs.schema.STAGE_HEAD, at
 * ``head_at``), copies the record (``n`` bytes from ``record_at``) to the ring at ``off`` and
 * stores base + off + n in the control word ``write_word`` after the bytes (a release store: the
 * writer process, which reads that word, then sees the whole record). When the record does not
 * fit below ``room_end`` it packs the header only and returns False: the recorder's Python paths
 * (ring end, backlog, dead writer, closed) take the record. It does no I/O, takes no lock and
 * allocates nothing.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>
#include <stdint.h>
#include <string.h>

#if defined(__BYTE_ORDER__) && __BYTE_ORDER__ != __ORDER_LITTLE_ENDIAN__
#error "the cycle record is little-endian: this module packs it in the host's order"
#endif

/* logs.schema.STAGE_HEAD, "<qqqIHHBBBbdd": the byte offsets of its fields */
enum { H_CYCLE = 0, H_T_MONO = 8, H_T_WALL = 16, H_FLAGS = 24, H_REJECTED = 28, H_MISSING = 30,
       H_OVERRUN = 32, H_HEALTH = 33, H_COMMANDS = 34, H_CATEGORY = 35, H_LATE = 36, H_COMPUTE = 44,
       HEAD_SIZE = 52 };

typedef struct {
    PyObject_HEAD
    Py_buffer ring;   /* the ring's data */
    Py_buffer ctl;    /* the control page (u64 words) */
    Py_buffer stage;  /* the loop's staged record (after bind_stage) */
    int has_stage;
    Py_ssize_t write_word, record_at, head_at;
    Py_ssize_t off, base, room_end;
    long long handed;
} Cursor;

static int
writable_buffer(PyObject *obj, Py_buffer *view, const char *what)
{
    if (PyObject_GetBuffer(obj, view, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS) < 0) {
        PyErr_Format(PyExc_TypeError, "RingCursor: %s must be a writable contiguous buffer", what);
        return -1;
    }
    return 0;
}

static int
Cursor_init(Cursor *self, PyObject *args, PyObject *kwds)
{
    static char *kwlist[] = {"ring", "ctl", "write_word", NULL};
    PyObject *ring, *ctl;
    Py_ssize_t write_word;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "OOn", kwlist, &ring, &ctl, &write_word))
        return -1;
    if (self->ring.obj != NULL) {
        PyErr_SetString(PyExc_RuntimeError, "RingCursor: already initialised");
        return -1;
    }
    if (writable_buffer(ring, &self->ring, "ring") < 0)
        return -1;
    if (writable_buffer(ctl, &self->ctl, "ctl") < 0) {
        PyBuffer_Release(&self->ring);
        return -1;
    }
    if (write_word < 0 || (write_word + 1) * 8 > self->ctl.len || ((uintptr_t)self->ctl.buf) % 8) {
        PyBuffer_Release(&self->ring);
        PyBuffer_Release(&self->ctl);
        PyErr_Format(PyExc_ValueError, "RingCursor: write_word %zd is not an aligned u64 word of "
                     "the %zd-byte control page", write_word, self->ctl.len);
        return -1;
    }
    self->write_word = write_word;
    self->off = self->base = 0;
    self->room_end = self->ring.len;
    self->handed = 0;
    return 0;
}

static void
release(Cursor *self)
{
    if (self->has_stage) {
        PyBuffer_Release(&self->stage);
        self->has_stage = 0;
    }
    if (self->ctl.obj != NULL)
        PyBuffer_Release(&self->ctl);
    if (self->ring.obj != NULL)
        PyBuffer_Release(&self->ring);
    self->room_end = -1;
}

static void
Cursor_dealloc(Cursor *self)
{
    release(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyObject *
Cursor_bind_stage(Cursor *self, PyObject *args)
{
    PyObject *stage;
    Py_ssize_t record_at, head_at;
    if (!PyArg_ParseTuple(args, "Onn:bind_stage", &stage, &record_at, &head_at))
        return NULL;
    if (self->ring.obj == NULL) {
        PyErr_SetString(PyExc_ValueError, "RingCursor: released");
        return NULL;
    }
    Py_buffer view;
    if (writable_buffer(stage, &view, "stage") < 0)
        return NULL;
    if (record_at < 0 || head_at < 0 || head_at + HEAD_SIZE > view.len || record_at > view.len) {
        PyBuffer_Release(&view);
        PyErr_Format(PyExc_ValueError, "RingCursor.bind_stage: record_at %zd / head_at %zd outside "
                     "the %zd-byte stage", record_at, head_at, view.len);
        return NULL;
    }
    if (self->has_stage)
        PyBuffer_Release(&self->stage);
    self->stage = view;
    self->has_stage = 1;
    self->record_at = record_at;
    self->head_at = head_at;
    Py_RETURN_NONE;
}

static PyObject *
Cursor_release(Cursor *self, PyObject *Py_UNUSED(ignored))
{
    release(self);
    Py_RETURN_NONE;
}

/* An integer argument in [lo, hi], as struct.pack would take it for its field. */
static int
int_arg(PyObject *obj, long long lo, long long hi, const char *name, long long *out)
{
    int overflow;
    long long v = PyLong_AsLongLongAndOverflow(obj, &overflow);
    if (v == -1 && PyErr_Occurred())
        return -1;
    if (overflow || v < lo || v > hi) {
        PyErr_Format(PyExc_OverflowError, "RingCursor.put: %s = %R is outside [%lld, %lld]",
                     name, obj, lo, hi);
        return -1;
    }
    *out = v;
    return 0;
}

static PyObject *
Cursor_put(Cursor *self, PyObject *const *args, Py_ssize_t nargs)
{
    /* put(n, nf, cycle, t_mono_ns, t_wall_ns, flags, rejected, missing, overrun, health,
     *     commands, category, wake_late_us, compute_us) -> bool */
    if (nargs != 14) {
        PyErr_Format(PyExc_TypeError, "RingCursor.put takes 14 arguments (%zd given)", nargs);
        return NULL;
    }
    Py_ssize_t n = PyLong_AsSsize_t(args[0]);
    if (n == -1 && PyErr_Occurred())
        return NULL;
    if (!self->has_stage) {
        if (self->room_end < 0)
            Py_RETURN_FALSE; /* released (the recorder closed): its Python paths say so */
        PyErr_SetString(PyExc_ValueError, "RingCursor.put: no stage bound (bind_stage)");
        return NULL;
    }
    if (n < 0 || self->record_at + n > self->stage.len) {
        PyErr_Format(PyExc_ValueError, "RingCursor.put: a %zd-byte record does not fit the "
                     "%zd-byte stage from %zd", n, self->stage.len, self->record_at);
        return NULL;
    }
    int nf = PyObject_IsTrue(args[1]);
    if (nf < 0)
        return NULL;
    long long cycle, t_mono, t_wall, flags, rejected, missing, overrun, health, commands, category;
    if (int_arg(args[2], INT64_MIN, INT64_MAX, "cycle", &cycle) < 0
        || int_arg(args[3], INT64_MIN, INT64_MAX, "t_mono_ns", &t_mono) < 0
        || int_arg(args[4], INT64_MIN, INT64_MAX, "t_wall_ns", &t_wall) < 0
        || int_arg(args[5], 0, UINT32_MAX, "flags", &flags) < 0
        || int_arg(args[6], 0, UINT16_MAX, "rejected", &rejected) < 0
        || int_arg(args[7], 0, UINT16_MAX, "missing", &missing) < 0
        || int_arg(args[8], 0, UINT8_MAX, "overrun", &overrun) < 0
        || int_arg(args[9], 0, UINT8_MAX, "health", &health) < 0
        || int_arg(args[10], 0, UINT8_MAX, "commands", &commands) < 0
        || int_arg(args[11], INT8_MIN, INT8_MAX, "category", &category) < 0)
        return NULL;
    double late = PyFloat_AsDouble(args[12]);
    if (late == -1.0 && PyErr_Occurred())
        return NULL;
    double compute = PyFloat_AsDouble(args[13]);
    if (compute == -1.0 && PyErr_Occurred())
        return NULL;

    char *h = (char *)self->stage.buf + self->head_at;
    int64_t q;
    uint32_t u32;
    uint16_t u16;
    q = (int64_t)cycle; memcpy(h + H_CYCLE, &q, 8);
    q = (int64_t)t_mono; memcpy(h + H_T_MONO, &q, 8);
    q = (int64_t)t_wall; memcpy(h + H_T_WALL, &q, 8);
    u32 = (uint32_t)flags; memcpy(h + H_FLAGS, &u32, 4);
    u16 = (uint16_t)rejected; memcpy(h + H_REJECTED, &u16, 2);
    u16 = (uint16_t)missing; memcpy(h + H_MISSING, &u16, 2);
    h[H_OVERRUN] = (char)(uint8_t)overrun;
    h[H_HEALTH] = (char)(uint8_t)health;
    h[H_COMMANDS] = (char)(uint8_t)commands;
    h[H_CATEGORY] = (char)(int8_t)category;
    memcpy(h + H_LATE, &late, 8);
    memcpy(h + H_COMPUTE, &compute, 8);

    Py_ssize_t off = self->off, end = off + n;
    if (end > self->room_end || end > self->ring.len)
        Py_RETURN_FALSE; /* no room known (or the ring's end, a backlog...): the Python paths */
    memcpy((char *)self->ring.buf + off, (char *)self->stage.buf + self->record_at, (size_t)n);
    /* after the bytes: the writer reads this word, then the record */
    __atomic_store_n((uint64_t *)self->ctl.buf + self->write_word, (uint64_t)(self->base + end),
                     __ATOMIC_RELEASE);
    self->off = end;
    self->handed += nf ? 2 : 1;
    Py_RETURN_TRUE;
}

static PyMethodDef Cursor_methods[] = {
    {"put", (PyCFunction)(void (*)(void))Cursor_put, METH_FASTCALL,
     "put(n, nf, cycle, t_mono_ns, t_wall_ns, flags, rejected, missing, overrun, health, commands,"
     " category, wake_late_us, compute_us) -> bool: the staged record's header packed, the record"
     " (n bytes, nf of them frames) copied into the ring and published; False (the header packed,"
     " nothing in the ring) when it does not fit below room_end."},
    {"bind_stage", (PyCFunction)Cursor_bind_stage, METH_VARARGS,
     "bind_stage(stage, record_at, head_at): the loop's staging buffer, where its record starts and"
     " where the per-cycle header goes."},
    {"release", (PyCFunction)Cursor_release, METH_NOARGS,
     "release(): let go of the buffers (the ring can then be closed); put writes nothing after."},
    {NULL}
};

static PyMemberDef Cursor_members[] = {
    {"off", T_PYSSIZET, offsetof(Cursor, off), 0, "write offset in the ring's data"},
    {"base", T_PYSSIZET, offsetof(Cursor, base), 0, "ring position where the current lap started"},
    {"room_end", T_PYSSIZET, offsetof(Cursor, room_end), 0,
     "put writes only below this offset (-1: not at all)"},
    {"handed", T_LONGLONG, offsetof(Cursor, handed), 0, "records accepted"},
    {NULL}
};

static PyTypeObject CursorType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "logs._handoff.RingCursor",
    .tp_doc = PyDoc_STR("RingCursor(ring, ctl, write_word): the loop's write position in the hand-off"
                        " ring and its compiled staged put (see logs.recorder)."),
    .tp_basicsize = sizeof(Cursor),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Cursor_init,
    .tp_dealloc = (destructor)Cursor_dealloc,
    .tp_methods = Cursor_methods,
    .tp_members = Cursor_members,
};

static struct PyModuleDef handoff_module = {
    PyModuleDef_HEAD_INIT, "logs._handoff",
    "The loop's record hand-off into the shared-memory ring, compiled (logs.recorder).", -1,
    NULL, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC
PyInit__handoff(void)
{
    if (PyType_Ready(&CursorType) < 0)
        return NULL;
    PyObject *m = PyModule_Create(&handoff_module);
    if (m == NULL)
        return NULL;
    Py_INCREF(&CursorType);
    if (PyModule_AddObject(m, "RingCursor", (PyObject *)&CursorType) < 0) {
        Py_DECREF(&CursorType);
        Py_DECREF(m);
        return NULL;
    }
    if (PyModule_AddIntConstant(m, "HEAD_SIZE", HEAD_SIZE) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
