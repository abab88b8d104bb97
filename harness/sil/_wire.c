/* The SIL server's per-tick wire work in C: the Sensor frame, the usual Actuator body, the spin-wait.
 *
 * Per tick the plant server builds one Sensor frame, waits for one Actuator frame and reads
 * its u. Measured right after mj_step on the 2-core VM of 2026-12-23 (medians, with the Python call
 * around each): building the frame 2.0 us here against 5.6 us for the former Python hand encoding,
 * reading the answer 3.0 us against 6.1 us; most of the Python cost was interpreter work on caches
 * that mj_step had just evicted.
 *
 *   sensor_frame(tick, t_s, z) -> bytes
 *       u32 length | u8 type 3 | Sensor{1: tick, 2: t_sim_s, 3: z packed}, proto3 (a field equal to
 *       its default left out: tick 0, t_s whose bits are those of +0.0, an empty z), the bytes
 *       the protobuf runtime writes (tests/harness/sil/test_sil_wire.py checks it for all inputs).
 *   parse_actuator(body, u_out) -> (tick, compute_ns) | None
 *       The canonical Actuator body of n_u = len(u_out) finite values -- field 1 (absent when 0),
 *       field 2 packed with exactly n_u doubles, field 3 (absent when 0), nothing else -- writes u
 *       into u_out; any other body (another field order, unpacked or another count of doubles,
 *       unknown fields, a NaN / inf, a varint over 64 bits) gives None and writes nothing, and the
 *       caller decodes it with the protobuf runtime, which accepts every valid encoding and names
 *       every fault.
 *   spin_read(fd, buf, spin_ns, max_b) -> int
 *       Poll the socket fd with non-blocking recv (sched_yield between polls, the GIL released) for
 *       up to spin_ns; the bytes that came (at most max_b, and at most 64 KiB) are appended to the
 *       bytearray buf.
 *       Returns their count, 0 at end of stream, -1 if nothing came or the connection was reset (the
 *       caller's blocking read then reports it). Another error raises OSError.
 *
 * Little-endian hosts only (the wire's doubles are little endian and are copied as they are).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <errno.h>
#include <math.h>
#include <sched.h>
#include <stdint.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>

#if !defined(__BYTE_ORDER__) || __BYTE_ORDER__ != __ORDER_LITTLE_ENDIAN__
#error "harness.sil._wire copies doubles as the wire's little-endian bytes: a little-endian host is needed"
#endif

enum { SENSOR = 3, HEADER_B = 5, VARINT_MAX_B = 10, SPIN_READ_MAX_B = 1 << 16 };

static size_t put_varint(uint8_t *b, uint64_t v) {
  size_t i = 0;
  while (v >= 0x80) {
    b[i++] = (uint8_t)(v & 0x7f) | 0x80;
    v >>= 7;
  }
  b[i++] = (uint8_t)v;
  return i;
}

/* the varint at b[*i] (end e); 0 if truncated or over 64 bits */
static int get_varint(const uint8_t *b, Py_ssize_t *i, Py_ssize_t e, uint64_t *out) {
  uint64_t v = 0;
  for (int k = 0; k < VARINT_MAX_B && *i < e; k++) {
    uint8_t c = b[(*i)++];
    if (k == VARINT_MAX_B - 1 && c > 1) return 0;
    v |= (uint64_t)(c & 0x7f) << (7 * k);
    if (!(c & 0x80)) {
      *out = v;
      return 1;
    }
  }
  return 0;
}

static int float64_buffer(PyObject *obj, Py_buffer *view, int writable) {
  if (PyObject_GetBuffer(obj, view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0)) < 0)
    return -1;
  const char *f = view->format;
  if (view->itemsize != 8 || !f || !(strcmp(f, "d") == 0 || strcmp(f, "<d") == 0 || strcmp(f, "=d") == 0)) {
    PyBuffer_Release(view);
    PyErr_SetString(PyExc_TypeError, "expected a C-contiguous float64 array");
    return -1;
  }
  return 0;
}

static PyObject *sensor_frame(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
  if (nargs != 3) {
    PyErr_SetString(PyExc_TypeError, "sensor_frame(tick, t_s, z)");
    return NULL;
  }
  uint64_t tick = PyLong_AsUnsignedLongLong(args[0]);
  if (tick == (uint64_t)-1 && PyErr_Occurred()) return NULL;
  double t = PyFloat_AsDouble(args[1]);
  if (t == -1.0 && PyErr_Occurred()) return NULL;
  Py_buffer z;
  if (float64_buffer(args[2], &z, 0) < 0) return NULL;
  Py_ssize_t zb = z.len;
  Py_ssize_t cap = HEADER_B + 1 + VARINT_MAX_B + 9 + 1 + VARINT_MAX_B + zb;
  PyObject *out = PyBytes_FromStringAndSize(NULL, cap);
  if (!out) {
    PyBuffer_Release(&z);
    return NULL;
  }
  uint8_t *b = (uint8_t *)PyBytes_AS_STRING(out), *p = b + HEADER_B;
  if (tick) {
    *p++ = 0x08;
    p += put_varint(p, tick);
  }
  uint64_t bits;
  memcpy(&bits, &t, 8);
  if (bits) {
    *p++ = 0x11;
    memcpy(p, &t, 8);
    p += 8;
  }
  if (zb) {
    *p++ = 0x1a;
    p += put_varint(p, (uint64_t)zb);
    memcpy(p, z.buf, (size_t)zb);
    p += zb;
  }
  PyBuffer_Release(&z);
  uint32_t n = (uint32_t)(p - b - HEADER_B);
  b[0] = n & 0xff; b[1] = n >> 8 & 0xff; b[2] = n >> 16 & 0xff; b[3] = n >> 24; b[4] = SENSOR;
  if (_PyBytes_Resize(&out, p - b) < 0) return NULL;
  return out;
}

static PyObject *parse_actuator(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
  if (nargs != 2) {
    PyErr_SetString(PyExc_TypeError, "parse_actuator(body, u_out)");
    return NULL;
  }
  Py_buffer body, u;
  if (PyObject_GetBuffer(args[0], &body, PyBUF_SIMPLE) < 0) return NULL;
  if (float64_buffer(args[1], &u, 1) < 0) {
    PyBuffer_Release(&body);
    return NULL;
  }
  const uint8_t *b = body.buf;
  Py_ssize_t i = 0, e = body.len, n_u = u.len / 8;
  uint64_t tick = 0, compute = 0, len = 0;
  int ok = 0;
  if (i < e && b[i] == 0x08 && (++i, !get_varint(b, &i, e, &tick))) goto done;
  if (n_u == 0 || i >= e || b[i++] != 0x12 || !get_varint(b, &i, e, &len) || len != (uint64_t)(8 * n_u)
      || e - i < 8 * n_u)
    goto done;
  const uint8_t *values = b + i;
  i += 8 * n_u;
  if (i < e && b[i] == 0x18 && (++i, !get_varint(b, &i, e, &compute))) goto done;
  if (i != e) goto done;
  for (Py_ssize_t k = 0; k < n_u; k++) {
    double x;
    memcpy(&x, values + 8 * k, 8);
    if (!isfinite(x)) goto done;
  }
  memcpy(u.buf, values, (size_t)(8 * n_u));
  ok = 1;
done:
  PyBuffer_Release(&body);
  PyBuffer_Release(&u);
  if (!ok) Py_RETURN_NONE;
  return Py_BuildValue("(KK)", (unsigned long long)tick, (unsigned long long)compute);
}

static int64_t now_ns(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
}

static PyObject *spin_read(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
  if (nargs != 4 || !PyByteArray_Check(args[1])) {
    PyErr_SetString(PyExc_TypeError, "spin_read(fd, buf: bytearray, spin_ns, max_b)");
    return NULL;
  }
  int fd = (int)PyLong_AsLong(args[0]);
  long long spin = PyLong_AsLongLong(args[2]);
  Py_ssize_t max_b = PyLong_AsSsize_t(args[3]);
  if (PyErr_Occurred()) return NULL;
  if (max_b <= 0) {
    PyErr_SetString(PyExc_ValueError, "max_b must be positive");
    return NULL;
  }
  PyObject *buf = args[1];
  char tmp[SPIN_READ_MAX_B];  /* received here, then appended: the bytearray is resized once, by what came */
  size_t want = (size_t)(max_b < SPIN_READ_MAX_B ? max_b : SPIN_READ_MAX_B);
  ssize_t k;
  int err = 0;
  Py_BEGIN_ALLOW_THREADS
  int64_t end = now_ns() + spin;
  for (;;) {
    k = recv(fd, tmp, want, MSG_DONTWAIT);
    if (k >= 0) break;
    if (errno != EAGAIN && errno != EWOULDBLOCK && errno != EINTR) {
      err = errno;
      break;
    }
    if (now_ns() >= end) break;
    sched_yield();
  }
  Py_END_ALLOW_THREADS
  if (k > 0) {
    Py_ssize_t old = PyByteArray_GET_SIZE(buf);
    if (PyByteArray_Resize(buf, old + k) < 0) return NULL;
    memcpy(PyByteArray_AS_STRING(buf) + old, tmp, (size_t)k);
  }
  if (k >= 0) return PyLong_FromSsize_t(k);
  if (err && err != ECONNRESET && err != EPIPE) {
    errno = err;
    return PyErr_SetFromErrno(PyExc_OSError);
  }
  return PyLong_FromLong(-1);
}

static PyMethodDef methods[] = {
  {"sensor_frame", (PyCFunction)(void (*)(void))sensor_frame, METH_FASTCALL, "sensor_frame(tick, t_s, z) -> bytes"},
  {"parse_actuator", (PyCFunction)(void (*)(void))parse_actuator, METH_FASTCALL,
   "parse_actuator(body, u_out) -> (tick, compute_ns) | None"},
  {"spin_read", (PyCFunction)(void (*)(void))spin_read, METH_FASTCALL, "spin_read(fd, buf, spin_ns, max_b) -> int"},
  {NULL, NULL, 0, NULL},
};

static struct PyModuleDef wire_module = {
  PyModuleDef_HEAD_INIT, "_wire", "The SIL server's per-tick wire work (see harness/sil/_wire.c).", 0, methods,
  NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__wire(void) {
  return PyModule_Create(&wire_module);
}
