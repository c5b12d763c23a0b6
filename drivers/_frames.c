/* The DBC's frame codecs, compiled: drivers._frames (see drivers/codec.py).
 *
 * Why C: a cycle of the 7-DOF arm encodes seven torque frames and decodes nine replies, and the
 * embedded drive target the other way round. drivers.codec generates Python for each message's
 * good path (an expression a signal, the CRC-8 table look-ups unrolled), which is as lean as
 * Python gets: ~4.7 us for the seven torque frames, ~0.35 us a joint-state frame, on the
 * development VMs, and 2-3x that in a running cycle. Here each is one call.
 *
 * Nothing here knows the DBC: each Decoder / Encoder is built from the tuples that
 * drivers.codec.FrameCodec derives from the DBC (cantools) at load, the same ones its reference
 * decoder and encoder use, and the CRC tables of drivers.e2e; the tests hold every result to the
 * reference's, value for value and byte for byte. Only the good path is here: a frame of the wrong length or
 * CRC goes to the codec's ``fail`` (which raises the typed error), a value out of range, not a
 * number or NaN to its ``slow`` encoder (which raises, or encodes what the good path does not
 * take, such as a numpy integer). No I/O, no lock, no state.
 *
 * Layout limits (a layout past them is refused at construction, and drivers.codec keeps its
 * reference): frames of 1-64 bytes, at most 64 signals, each of 1-63 bits inside the
 * frame; decoded physical values are the raw integer (scale 1, offset 0), an integer (integer
 * scale and offset) or raw * scale + offset in double precision (a float scale), exactly as the
 * Python computes them (this file is compiled without contraction of a * b + c into an FMA).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#define MAX_LEN 64
#define MAX_SIGNALS 64
#define EXACT_INT 9007199254740992.0 /* 2^53: ints and doubles agree below this */

enum { RAW = 0, INT = 1, FLOAT = 2 };

typedef struct {
    int start, bits;
    uint64_t mask, sign; /* sign: the value of the sign bit of a signed signal, else 0 */
    int kind;            /* decoding: RAW, INT or FLOAT */
    long long iscale, ioffset;
    double scale, offset;
    int identity;  /* encoding: round(v), else round((v - offset) / scale) */
    double lo, hi; /* encoding: the DBC range, +-inf where the DBC gives none */
} Signal;

typedef struct {
    int length, crc_bytes, counter_shift, n;
    unsigned crc_init;
    uint8_t t8[256];
    uint16_t t16[256];
    Signal s[MAX_SIGNALS];
} Layout;

/* --- layout ------------------------------------------------------------------------------- */
static int
get_tables(Layout *L, PyObject *crc8, PyObject *crc16)
{
    Py_buffer a, b;
    if (PyObject_GetBuffer(crc8, &a, PyBUF_SIMPLE) < 0)
        return -1;
    if (PyObject_GetBuffer(crc16, &b, PyBUF_SIMPLE) < 0) {
        PyBuffer_Release(&a);
        return -1;
    }
    int ok = a.len == 256 && b.len == 512;
    if (ok) {
        memcpy(L->t8, a.buf, 256);
        for (int i = 0; i < 256; i++) /* little-endian u16 */
            L->t16[i] = (uint16_t)(((const uint8_t *)b.buf)[2 * i] | ((const uint8_t *)b.buf)[2 * i + 1] << 8);
    }
    PyBuffer_Release(&a);
    PyBuffer_Release(&b);
    if (!ok) {
        PyErr_SetString(PyExc_ValueError, "CRC tables: 256 bytes (CRC-8) and 512 (CRC-16, u16 little-endian)");
        return -1;
    }
    return 0;
}

static int
check_frame(Layout *L, int length, int crc_bytes, long crc_init)
{
    if (length < 1 || length > MAX_LEN || (crc_bytes != 1 && crc_bytes != 2) || length < crc_bytes ||
        crc_init < 0 || crc_init > (crc_bytes == 1 ? 0xFF : 0xFFFF)) {
        PyErr_SetString(PyExc_ValueError, "frame: 1-64 bytes, a CRC of 1 or 2 bytes and its init value");
        return -1;
    }
    L->length = length;
    L->crc_bytes = crc_bytes;
    L->crc_init = (unsigned)crc_init;
    return 0;
}

static int
check_bits(Layout *L, Signal *s, long start, uint64_t mask)
{
    int bits = 0;
    while (bits < 64 && (mask >> bits) & 1)
        bits++;
    if (start < 0 || bits < 1 || bits > 63 || mask != ((UINT64_C(1) << bits) - 1) ||
        start + bits > 8 * L->length) {
        PyErr_SetString(PyExc_ValueError, "signal: 1-63 bits (mask 2^bits - 1) inside the frame");
        return -1;
    }
    s->start = (int)start;
    s->bits = bits;
    s->mask = mask;
    return 0;
}

/* --- bits and CRCs ------------------------------------------------------------------------ */
static uint64_t
get_bits(const uint8_t *b, int pos, int bits)
{
    uint64_t v = 0;
    for (int got = 0; got < bits;) {
        int off = pos & 7, take = 8 - off;
        if (take > bits - got)
            take = bits - got;
        v |= (uint64_t)((b[pos >> 3] >> off) & ((1u << take) - 1)) << got;
        got += take;
        pos += take;
    }
    return v;
}

static void
put_bits(uint8_t *b, int pos, int bits, uint64_t v)
{
    for (int put = 0; put < bits;) {
        int off = pos & 7, take = 8 - off;
        if (take > bits - put)
            take = bits - put;
        b[pos >> 3] |= (uint8_t)(((v >> put) & ((1u << take) - 1)) << off);
        put += take;
        pos += take;
    }
}

/* The E2E CRC (drivers.e2e): CRC-8 over bytes 1.., CRC-16 (crc_hqx) over bytes 2.., each from
 * the register after the data ID (crc_init). */
static unsigned
frame_crc(const Layout *L, const uint8_t *b)
{
    unsigned c = L->crc_init;
    if (L->crc_bytes == 1) {
        for (int i = 1; i < L->length; i++)
            c = L->t8[c ^ b[i]];
        return c ^ 0xFF;
    }
    for (int i = 2; i < L->length; i++)
        c = ((c << 8) & 0xFF00) ^ L->t16[((c >> 8) ^ b[i]) & 0xFF];
    return c;
}

/* --- Decoder ------------------------------------------------------------------------------ */
typedef struct {
    PyObject_HEAD
    Layout L;
    PyObject *fail;
} Decoder;

static void
Decoder_dealloc(Decoder *self)
{
    Py_XDECREF(self->fail);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* Decoder(length, crc_bytes, crc_init, crc8_table, crc16_table, signals, fail): signals as
 * FrameCodec._dec, (start, mask, sign, scale, offset, identity) in DBC order. */
static int
Decoder_init(Decoder *self, PyObject *args, PyObject *kwds)
{
    int length, crc_bytes;
    long crc_init;
    PyObject *t8, *t16, *signals, *fail;
    if (!PyArg_ParseTuple(args, "iilOOO!O:Decoder", &length, &crc_bytes, &crc_init, &t8, &t16, &PyTuple_Type,
                          &signals, &fail))
        return -1;
    Layout *L = &self->L;
    if (check_frame(L, length, crc_bytes, crc_init) < 0 || get_tables(L, t8, t16) < 0)
        return -1;
    Py_ssize_t n = PyTuple_GET_SIZE(signals);
    if (n > MAX_SIGNALS) {
        PyErr_SetString(PyExc_ValueError, "Decoder: at most 64 signals");
        return -1;
    }
    for (Py_ssize_t k = 0; k < n; k++) {
        Signal *s = &L->s[k];
        long start;
        unsigned long long mask, sign;
        PyObject *scale, *offset;
        int identity;
        if (!PyArg_ParseTuple(PyTuple_GET_ITEM(signals, k), "lKKOOp:signal", &start, &mask, &sign, &scale,
                              &offset, &identity))
            return -1;
        if (check_bits(L, s, start, mask) < 0)
            return -1;
        if (sign != 0 && sign != (UINT64_C(1) << (s->bits - 1))) {
            PyErr_SetString(PyExc_ValueError, "signal: the sign bit is the top bit, or 0 (unsigned)");
            return -1;
        }
        s->sign = sign;
        if (identity) {
            s->kind = RAW;
        } else if (PyLong_CheckExact(scale) && PyLong_CheckExact(offset)) {
            s->kind = INT;
            s->iscale = PyLong_AsLongLong(scale);
            s->ioffset = PyLong_AsLongLong(offset);
            if (PyErr_Occurred())
                return -1;
        } else if (PyFloat_CheckExact(scale) && (PyFloat_CheckExact(offset) || PyLong_CheckExact(offset))) {
            s->kind = FLOAT;
            s->scale = PyFloat_AS_DOUBLE(scale);
            s->offset = PyFloat_AsDouble(offset);
            if (PyErr_Occurred())
                return -1;
        } else {
            PyErr_SetString(PyExc_ValueError, "signal: a float scale, or an integer scale and offset");
            return -1;
        }
    }
    L->n = (int)n;
    Py_INCREF(fail);
    Py_XSETREF(self->fail, fail);
    return 0;
}

static PyObject *
decode_bytes(Decoder *self, PyObject *data, const uint8_t *b, Py_ssize_t len)
{
    const Layout *L = &self->L;
    if (len != L->length)
        return PyObject_CallOneArg(self->fail, data);
    unsigned got = L->crc_bytes == 1 ? b[0] : (unsigned)(b[0] | b[1] << 8);
    if (got != frame_crc(L, b))
        return PyObject_CallOneArg(self->fail, data);
    PyObject *out = PyList_New(L->n);
    if (out == NULL)
        return NULL;
    for (int k = 0; k < L->n; k++) {
        const Signal *s = &L->s[k];
        uint64_t u = get_bits(b, s->start, s->bits);
        /* a signed signal's sign extended: u - 2^bits, as the Python's v -= sign << 1 */
        long long v = (s->sign && (u & s->sign)) ? (long long)(u | ~s->mask) : (long long)u;
        PyObject *x = s->kind == RAW     ? PyLong_FromLongLong(v)
                      : s->kind == INT ? PyLong_FromLongLong(v * s->iscale + s->ioffset)
                                       : PyFloat_FromDouble((double)v * s->scale + s->offset);
        if (x == NULL) {
            Py_DECREF(out);
            return NULL;
        }
        PyList_SET_ITEM(out, k, x);
    }
    return out;
}

static PyObject *
Decoder_call(Decoder *self, PyObject *data)
{
    if (self->fail == NULL) { /* made with __new__ alone */
        PyErr_SetString(PyExc_ValueError, "Decoder: not initialised");
        return NULL;
    }
    if (PyBytes_CheckExact(data))
        return decode_bytes(self, data, (const uint8_t *)PyBytes_AS_STRING(data), PyBytes_GET_SIZE(data));
    Py_buffer view;
    if (PyObject_GetBuffer(data, &view, PyBUF_SIMPLE) < 0) { /* not bytes-like (a list of ints...): fail's */
        PyErr_Clear();
        return PyObject_CallOneArg(self->fail, data);
    }
    PyObject *r = decode_bytes(self, data, (const uint8_t *)view.buf, view.len);
    PyBuffer_Release(&view);
    return r;
}

static PyMethodDef Decoder_methods[] = {
    {"decode", (PyCFunction)Decoder_call, METH_O,
     "decode(data): every signal in DBC order, physical units (FrameCodec.decode_values); a frame of "
     "the wrong length or CRC goes to fail(data)."},
    {NULL},
};

static PyTypeObject DecoderType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "drivers._frames.Decoder",
    .tp_doc = PyDoc_STR("Decoder(length, crc_bytes, crc_init, crc8_table, crc16_table, signals, fail): one "
                        "message's compiled decoder (drivers.codec.FrameCodec)."),
    .tp_basicsize = sizeof(Decoder),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Decoder_init,
    .tp_dealloc = (destructor)Decoder_dealloc,
    .tp_methods = Decoder_methods,
};

/* --- Encoder ------------------------------------------------------------------------------ */
typedef struct {
    PyObject_HEAD
    Layout L;
    PyObject *slow;
} Encoder;

static void
Encoder_dealloc(Encoder *self)
{
    Py_XDECREF(self->slow);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* Encoder(length, crc_bytes, crc_init, crc8_table, crc16_table, counter_shift, signals, slow):
 * signals as FrameCodec._enc, (name, start, mask, scale, offset, identity, lo, hi) in the order
 * of its payload_names. */
static int
Encoder_init(Encoder *self, PyObject *args, PyObject *kwds)
{
    int length, crc_bytes, counter_shift;
    long crc_init;
    PyObject *t8, *t16, *signals, *slow;
    if (!PyArg_ParseTuple(args, "iilOOiO!O:Encoder", &length, &crc_bytes, &crc_init, &t8, &t16, &counter_shift,
                          &PyTuple_Type, &signals, &slow))
        return -1;
    Layout *L = &self->L;
    if (check_frame(L, length, crc_bytes, crc_init) < 0 || get_tables(L, t8, t16) < 0)
        return -1;
    if (counter_shift < 0 || counter_shift + 4 > 8 * length) {
        PyErr_SetString(PyExc_ValueError, "Encoder: the 4-bit counter must lie inside the frame");
        return -1;
    }
    L->counter_shift = counter_shift;
    Py_ssize_t n = PyTuple_GET_SIZE(signals);
    if (n > MAX_SIGNALS) {
        PyErr_SetString(PyExc_ValueError, "Encoder: at most 64 signals");
        return -1;
    }
    for (Py_ssize_t k = 0; k < n; k++) {
        Signal *s = &L->s[k];
        PyObject *name, *scale, *offset, *lo, *hi;
        long start;
        unsigned long long mask;
        int identity;
        if (!PyArg_ParseTuple(PyTuple_GET_ITEM(signals, k), "OlKOOpOO:signal", &name, &start, &mask, &scale,
                              &offset, &identity, &lo, &hi))
            return -1;
        if (check_bits(L, s, start, mask) < 0)
            return -1;
        s->identity = identity;
        s->scale = PyFloat_AsDouble(scale);
        s->offset = PyFloat_AsDouble(offset);
        s->lo = PyFloat_AsDouble(lo);
        s->hi = PyFloat_AsDouble(hi);
        if (PyErr_Occurred())
            return -1;
        if (!identity && s->scale == 0.0) {
            PyErr_SetString(PyExc_ValueError, "signal: a scale other than 0");
            return -1;
        }
    }
    L->n = (int)n;
    Py_INCREF(slow);
    Py_XSETREF(self->slow, slow);
    return 0;
}

/* The raw field of value v for signal s, as the reference encoder computes it: 1, or 0 where
 * this good path does not take v (out of the DBC range, NaN, not an int or float, too large),
 * which then goes to the reference (``slow``). */
static int
raw_value(const Signal *s, PyObject *v, long long *r)
{
    double x, y;
    if (PyFloat_Check(v)) {
        x = PyFloat_AS_DOUBLE(v);
    } else if (PyLong_Check(v)) {
        int overflow;
        long long i = PyLong_AsLongLongAndOverflow(v, &overflow);
        if (overflow || (i == -1 && PyErr_Occurred())) {
            PyErr_Clear();
            return 0;
        }
        if (i > EXACT_INT || i < -EXACT_INT)
            return 0;
        x = (double)i;
        if (!(s->lo <= x && x <= s->hi))
            return 0;
        if (s->identity) {
            *r = i;
            return 1;
        }
        goto scaled;
    } else {
        return 0;
    }
    if (!(s->lo <= x && x <= s->hi)) /* also false for NaN */
        return 0;
    if (s->identity) {
        y = nearbyint(x); /* round(): halves to even, as the default rounding mode does */
        goto done;
    }
scaled:
    y = nearbyint((x - s->offset) / s->scale);
done:
    if (!(y > -EXACT_INT && y < EXACT_INT))
        return 0;
    *r = (long long)y;
    return 1;
}

/* The frame of these values (n of them, payload order) and counter into b; 0: not taken. */
static int
encode_into(const Layout *L, PyObject *const *values, Py_ssize_t n, long long counter, uint8_t *b)
{
    if (n != L->n)
        return 0;
    memset(b, 0, (size_t)L->length);
    for (int k = 0; k < L->n; k++) {
        long long r;
        if (!raw_value(&L->s[k], values[k], &r))
            return 0;
        put_bits(b, L->s[k].start, L->s[k].bits, (uint64_t)r & L->s[k].mask);
    }
    put_bits(b, L->counter_shift, 4, (uint64_t)counter & 15);
    unsigned c = frame_crc(L, b);
    b[0] = (uint8_t)(c & 0xFF);
    if (L->crc_bytes == 2)
        b[1] = (uint8_t)(c >> 8);
    return 1;
}

static PyObject *
Encoder_encode(Encoder *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "encode(counter, values)");
        return NULL;
    }
    if (self->slow == NULL) { /* made with __new__ alone */
        PyErr_SetString(PyExc_ValueError, "Encoder: not initialised");
        return NULL;
    }
    uint8_t b[MAX_LEN];
    int ok = 0;
    long long counter = PyLong_Check(args[0]) ? PyLong_AsLongLong(args[0]) : (PyErr_SetNone(PyExc_TypeError), -1);
    if (counter == -1 && PyErr_Occurred()) {
        PyErr_Clear();
    } else {
        PyObject *seq = PySequence_Fast(args[1], "values");
        if (seq == NULL) {
            PyErr_Clear();
        } else {
            ok = encode_into(&self->L, PySequence_Fast_ITEMS(seq), PySequence_Fast_GET_SIZE(seq), counter, b);
            Py_DECREF(seq);
        }
    }
    if (!ok)
        return PyObject_Vectorcall(self->slow, args, 2, NULL);
    return PyBytes_FromStringAndSize((const char *)b, self->L.length);
}

static PyMethodDef Encoder_methods[] = {
    {"encode", (PyCFunction)(void (*)(void))Encoder_encode, METH_FASTCALL,
     "encode(counter, values): the frame's bytes, counter and CRC filled in (FrameCodec.encode_seq); "
     "values it does not take go to slow(counter, values)."},
    {NULL},
};

static PyTypeObject EncoderType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "drivers._frames.Encoder",
    .tp_doc = PyDoc_STR("Encoder(length, crc_bytes, crc_init, crc8_table, crc16_table, counter_shift, signals, "
                        "slow): one message's compiled encoder (drivers.codec.FrameCodec)."),
    .tp_basicsize = sizeof(Encoder),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Encoder_init,
    .tp_dealloc = (destructor)Encoder_dealloc,
    .tp_methods = Encoder_methods,
};

/* --- Batch: a cycle's torque frames ------------------------------------------------------- */
#define MAX_FRAMES 64

typedef struct {
    PyObject_HEAD
    Py_ssize_t n;
    PyObject *ids[MAX_FRAMES];      /* the frame IDs, as ints */
    Encoder *enc[MAX_FRAMES];
    int mode_first[MAX_FRAMES];     /* payload order (Mode, Torque), else (Torque, Mode) */
} Batch;

static void
Batch_dealloc(Batch *self)
{
    for (Py_ssize_t j = 0; j < self->n; j++) {
        Py_XDECREF(self->ids[j]);
        Py_XDECREF((PyObject *)self->enc[j]);
    }
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* Batch(frames): frames ((frame_id, Encoder of two payload signals, mode_first), ...), one a joint. */
static int
Batch_init(Batch *self, PyObject *args, PyObject *kwds)
{
    PyObject *frames;
    if (!PyArg_ParseTuple(args, "O!:Batch", &PyTuple_Type, &frames))
        return -1;
    Py_ssize_t n = PyTuple_GET_SIZE(frames);
    if (self->n != 0 || n < 1 || n > MAX_FRAMES) {
        PyErr_SetString(PyExc_ValueError, "Batch: 1-64 frames, once");
        return -1;
    }
    for (Py_ssize_t j = 0; j < n; j++) {
        PyObject *fid, *enc;
        int mode_first;
        if (!PyArg_ParseTuple(PyTuple_GET_ITEM(frames, j), "O!O!p:frame", &PyLong_Type, &fid, &EncoderType, &enc,
                              &mode_first))
            return -1;
        if (((Encoder *)enc)->L.n != 2) {
            PyErr_SetString(PyExc_ValueError, "Batch: a torque frame has two payload signals (Mode, Torque)");
            return -1;
        }
        Py_INCREF(fid);
        Py_INCREF(enc);
        self->ids[j] = fid;
        self->enc[j] = (Encoder *)enc;
        self->mode_first[j] = mode_first;
        self->n = j + 1;
    }
    return 0;
}

/* batch(tau, mode, counters): [(frame_id, bytes), ...] with every counter advanced, or None with
 * nothing changed when a value is not taken (command_frames then goes frame by frame, which
 * raises for it) or counters is not a dict. */
static PyObject *
Batch_call(Batch *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "batch(tau, mode, counters)");
        return NULL;
    }
    PyObject *mode = args[1], *counters = args[2];
    if (self->n == 0) { /* made with __new__ alone */
        PyErr_SetString(PyExc_ValueError, "Batch: not initialised");
        return NULL;
    }
    if (!PyDict_Check(counters))
        Py_RETURN_NONE;
    PyObject *seq = PySequence_Fast(args[0], "tau");
    if (seq == NULL) {
        PyErr_Clear();
        Py_RETURN_NONE;
    }
    Py_ssize_t n = self->n;
    uint8_t b[MAX_FRAMES][MAX_LEN];
    long long c[MAX_FRAMES];
    int ok = PySequence_Fast_GET_SIZE(seq) == n;
    PyObject *const *tau = PySequence_Fast_ITEMS(seq);
    for (Py_ssize_t j = 0; ok && j < n; j++) {
        PyObject *last = PyDict_GetItemWithError(counters, self->ids[j]);
        long long prev = -1;
        if (last != NULL) {
            prev = PyLong_Check(last) ? PyLong_AsLongLong(last) : -1;
            if (!PyLong_Check(last) || (prev == -1 && PyErr_Occurred())) {
                PyErr_Clear();
                ok = 0;
                break;
            }
        } else if (PyErr_Occurred()) {
            PyErr_Clear();
            ok = 0;
            break;
        }
        c[j] = ((prev + 1) % 16 + 16) % 16; /* Python's modulo */
        PyObject *v[2] = {self->mode_first[j] ? mode : tau[j], self->mode_first[j] ? tau[j] : mode};
        ok = encode_into(&self->enc[j]->L, v, 2, c[j], b[j]);
    }
    Py_DECREF(seq);
    if (!ok)
        Py_RETURN_NONE;
    PyObject *out = PyList_New(n);
    if (out == NULL)
        return NULL;
    for (Py_ssize_t j = 0; j < n; j++) {
        PyObject *cj = PyLong_FromLongLong(c[j]);
        PyObject *d = PyBytes_FromStringAndSize((const char *)b[j], self->enc[j]->L.length);
        PyObject *pair = (cj && d) ? PyTuple_Pack(2, self->ids[j], d) : NULL;
        int set = pair ? PyDict_SetItem(counters, self->ids[j], cj) : -1;
        Py_XDECREF(cj);
        Py_XDECREF(d);
        if (set < 0) {
            Py_XDECREF(pair);
            Py_DECREF(out);
            return NULL;
        }
        PyList_SET_ITEM(out, j, pair);
    }
    return out;
}

static PyMethodDef Batch_methods[] = {
    {"encode", (PyCFunction)(void (*)(void))Batch_call, METH_FASTCALL,
     "encode(tau, mode, counters): a cycle's torque frames, one a joint (CycleCodec.command_frames); "
     "None, nothing changed, for what the frame-by-frame path must refuse."},
    {NULL},
};

static PyTypeObject BatchType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "drivers._frames.Batch",
    .tp_doc = PyDoc_STR("Batch(frames): a cycle's torque frames, compiled (drivers.cycle_codec.CycleCodec)."),
    .tp_basicsize = sizeof(Batch),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Batch_init,
    .tp_dealloc = (destructor)Batch_dealloc,
    .tp_methods = Batch_methods,
};

/* --- FrameMaker: drivers.bus.Frame objects for (frame_id, data) pairs ------------------------- */
/* The attributes of a can.Message, in the order FrameMaker takes their member descriptors. */
enum { A_TIMESTAMP, A_ID, A_EXTENDED, A_REMOTE, A_ERROR, A_CHANNEL, A_FD, A_RX, A_BRS, A_ESI, A_DATA, A_DLC,
       N_ATTRS };

typedef struct {
    PyObject_HEAD
    PyTypeObject *cls;
    Py_ssize_t off[N_ATTRS];
    PyObject *zero; /* 0.0, the timestamp of a frame not yet sent */
} FrameMaker;

static void
FrameMaker_dealloc(FrameMaker *self)
{
    Py_XDECREF(self->cls);
    Py_XDECREF(self->zero);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* FrameMaker(cls, descriptors): cls drivers.bus.Frame (every attribute a slot), descriptors the
 * member descriptors of timestamp, arbitration_id, is_extended_id, is_remote_frame,
 * is_error_frame, channel, is_fd, is_rx, bitrate_switch, error_state_indicator, data, dlc. */
static int
FrameMaker_init(FrameMaker *self, PyObject *args, PyObject *kwds)
{
    PyObject *cls, *descr;
    if (self->cls != NULL) {
        PyErr_SetString(PyExc_ValueError, "FrameMaker: initialised once");
        return -1;
    }
    if (!PyArg_ParseTuple(args, "O!O!:FrameMaker", &PyType_Type, &cls, &PyTuple_Type, &descr))
        return -1;
    PyTypeObject *t = (PyTypeObject *)cls;
    if (PyTuple_GET_SIZE(descr) != N_ATTRS || t->tp_dictoffset != 0 || t->tp_itemsize != 0) {
        PyErr_SetString(PyExc_ValueError, "FrameMaker: a class whose attributes are all slots, and 12 descriptors");
        return -1;
    }
    for (int i = 0; i < N_ATTRS; i++) {
        PyObject *d = PyTuple_GET_ITEM(descr, i);
        if (!PyObject_TypeCheck(d, &PyMemberDescr_Type)) {
            PyErr_SetString(PyExc_ValueError, "FrameMaker: each attribute must be a slot (member descriptor)");
            return -1;
        }
        PyMemberDescrObject *m = (PyMemberDescrObject *)d;
        if (m->d_member->type != T_OBJECT_EX || (m->d_member->flags & READONLY) ||
            !PyType_IsSubtype(t, PyDescr_TYPE(m)) || m->d_member->offset < (Py_ssize_t)sizeof(PyObject) ||
            m->d_member->offset + (Py_ssize_t)sizeof(PyObject *) > t->tp_basicsize) {
            PyErr_SetString(PyExc_ValueError, "FrameMaker: a slot of the class, writable, holding an object");
            return -1;
        }
        self->off[i] = m->d_member->offset;
    }
    self->zero = PyFloat_FromDouble(0.0);
    if (self->zero == NULL)
        return -1;
    Py_INCREF(cls);
    self->cls = t;
    return 0;
}

static inline void
set_slot(PyObject *obj, Py_ssize_t off, PyObject *v)
{
    Py_INCREF(v);
    *(PyObject **)((char *)obj + off) = v; /* a fresh object: the slot was empty */
}

/* frames(pairs): [Frame(frame_id, data) for frame_id, data in pairs], as drivers.bus.frames_of. */
static PyObject *
FrameMaker_frames(FrameMaker *self, PyObject *pairs)
{
    if (self->cls == NULL) {
        PyErr_SetString(PyExc_ValueError, "FrameMaker: not initialised");
        return NULL;
    }
    PyObject *seq = PySequence_Fast(pairs, "frames_of: a sequence of (frame_id, data) pairs");
    if (seq == NULL)
        return NULL;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(seq);
    PyObject *out = PyList_New(n);
    if (out == NULL) {
        Py_DECREF(seq);
        return NULL;
    }
    PyObject *const *items = PySequence_Fast_ITEMS(seq);
    for (Py_ssize_t j = 0; j < n; j++) {
        PyObject *pair = items[j], *fid, *data;
        if (PyTuple_Check(pair) && PyTuple_GET_SIZE(pair) == 2) {
            fid = PyTuple_GET_ITEM(pair, 0);
            data = PyTuple_GET_ITEM(pair, 1);
        } else if (PyList_Check(pair) && PyList_GET_SIZE(pair) == 2) {
            fid = PyList_GET_ITEM(pair, 0);
            data = PyList_GET_ITEM(pair, 1);
        } else {
            PyErr_SetString(PyExc_TypeError, "frames_of: each frame is a (frame_id, data) pair");
            goto fail;
        }
        Py_ssize_t len = PyObject_Size(data);
        if (len < 0)
            goto fail;
        PyObject *dlc = PyLong_FromSsize_t(len);
        if (dlc == NULL)
            goto fail;
        PyObject *m = self->cls->tp_alloc(self->cls, 0);
        if (m == NULL) {
            Py_DECREF(dlc);
            goto fail;
        }
        PyObject *fd = len > 8 ? Py_True : Py_False;
        const Py_ssize_t *o = self->off;
        set_slot(m, o[A_TIMESTAMP], self->zero);
        set_slot(m, o[A_ID], fid);
        set_slot(m, o[A_EXTENDED], Py_False);
        set_slot(m, o[A_REMOTE], Py_False);
        set_slot(m, o[A_ERROR], Py_False);
        set_slot(m, o[A_CHANNEL], Py_None);
        set_slot(m, o[A_FD], fd);
        set_slot(m, o[A_RX], Py_True);
        set_slot(m, o[A_BRS], fd);
        set_slot(m, o[A_ESI], Py_False);
        set_slot(m, o[A_DATA], data);
        *(PyObject **)((char *)m + o[A_DLC]) = dlc; /* (the new reference) */
        PyList_SET_ITEM(out, j, m);
    }
    Py_DECREF(seq);
    return out;
fail:
    Py_DECREF(seq);
    Py_DECREF(out); /* (the unset items are NULL: list dealloc skips them) */
    return NULL;
}

static PyMethodDef FrameMaker_methods[] = {
    {"frames", (PyCFunction)FrameMaker_frames, METH_O,
     "frames(pairs): [Frame(frame_id, data) for frame_id, data in pairs] (drivers.bus.frames_of)."},
    {NULL},
};

static PyTypeObject FrameMakerType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "drivers._frames.FrameMaker",
    .tp_doc = PyDoc_STR("FrameMaker(cls, descriptors): drivers.bus.Frame objects made with their slots set "
                        "directly (drivers.bus.frames_of)."),
    .tp_basicsize = sizeof(FrameMaker),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)FrameMaker_init,
    .tp_dealloc = (destructor)FrameMaker_dealloc,
    .tp_methods = FrameMaker_methods,
};

/* --- module ------------------------------------------------------------------------------- */
static struct PyModuleDef frames_module = {
    PyModuleDef_HEAD_INIT, "drivers._frames",
    "The DBC's frame codecs, compiled (drivers.codec, drivers.cycle_codec).", -1,
    NULL, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC
PyInit__frames(void)
{
    if (PyType_Ready(&DecoderType) < 0 || PyType_Ready(&EncoderType) < 0 || PyType_Ready(&BatchType) < 0 ||
        PyType_Ready(&FrameMakerType) < 0)
        return NULL;
    PyObject *m = PyModule_Create(&frames_module);
    if (m == NULL)
        return NULL;
    PyTypeObject *types[] = {&DecoderType, &EncoderType, &BatchType, &FrameMakerType};
    const char *names[] = {"Decoder", "Encoder", "Batch", "FrameMaker"};
    for (int i = 0; i < 4; i++) {
        Py_INCREF(types[i]);
        if (PyModule_AddObject(m, names[i], (PyObject *)types[i]) < 0) {
            Py_DECREF(types[i]);
            Py_DECREF(m);
            return NULL;
        }
    }
    return m;
}
