/* Native mjcb_passive for the truss's full modal damping matrix: qfrc_passive -= D qvel.
 *
 * MuJoCo calls mjcb_passive at every force evaluation (each RK4 stage). As a
 * Python callable it costs a GIL round trip and two array wraps per call,
 * ~25-30 % of the step; as this C function (handed to mujoco.set_mjcb_passive
 * as a ctypes function pointer) the bindings install it as the raw callback
 * and MuJoCo calls it without Python.
 *
 * State: mjcb_passive is one pointer for the whole process, so this file
 * keeps one damping matrix for the whole process too (g_d, g_n, g_error).
 * harness.sim.plant.modal_damping sets it before installing the callback and
 * clears it after removing it, and refuses to nest; the matrix is only read
 * while the callback is installed, so stepping from several threads is safe.
 *
 * Summation order: OpenBLAS's dgemv_t order (kernel/x86_64/dgemv_t_4.c and its Haswell
 * micro-kernel), applied to the rows of D:
 *   rows in groups of 4: four lanes, lane l fma-accumulates D_ij v_j for j = l mod 4
 *     in j order, then (l0 + l2) + (l1 + l3);
 *   then 2 rows if n mod 4 >= 2: two lanes (even j, odd j), rounded products, l0 + l1;
 *   then 1 row if n is odd: four lanes as above, rounded products;
 *   the n mod 4 leftover columns, every row: y = fma(D_i0, v_0, y) for one,
 *     y + fma(D_i0, v_0, D_i1 v_1) for two, y + fma(D_i2, v_2, fma(D_i0, v_0, D_i1 v_1)) for three;
 * then qfrc_passive_i -= y_i. The order is fixed here, not by the CPU: fma is correctly rounded
 * everywhere (AVX2/FMA instructions where the CPU has them, picked at run time, C's fma()
 * otherwise), and setup.py compiles with -ffp-contract=off so that no other product is fused;
 * tests/harness/sim/test_plant.py checks it bitwise against a rational-arithmetic oracle for n = 1 .. 40.
 *
 * What it matches: numpy's D @ v bit for bit where numpy's OpenBLAS runs its Haswell, Zen or
 * SkylakeX core (checked on OpenBLAS 0.3.31 for every n from 1 to 200); under another core
 * (OPENBLAS_CORETYPE=Sandybridge, Nehalem, ...) or another BLAS, numpy's product differs by the
 * rounding of another summation order, |dy_i| <= n eps sum_j |D_ij v_j| (Higham, Accuracy and
 * Stability of Numerical Algorithms, Sec. 3.1), and tests/harness/sim/test_plant.py compares a step with the
 * Python callback at that bound. Bitwise agreement with one BLAS kernel is no longer relied on:
 * D itself comes from LAPACK (modal damping from eigh), so runs on other kernels differ anyway
 * (a bar's spring force k (L - L0) is rounded at ulp(L) ~ 2e-16 m against deflections ~1e-8 m,
 * so one ulp soon flips a tendon length's rounding: impulse data then differ at ~1e-8
 * relative); tests/test_reference.py states the tolerances this gives (benchmarks/
 * study_blas_kernels.py measures them). From n = 2048 on OpenBLAS blocks the columns, so the
 * slot refuses such sizes.
 *
 * The only Python API used is the empty module init that setuptools needs to
 * build and import this as harness.sim._damping; the functions are reached
 * with ctypes. MuJoCo is used through its headers only (struct layout and
 * mjVERSION_HEADER): nothing links against libmujoco, and mju_error is handed
 * in by the caller. The struct layout ties the build to one MuJoCo version,
 * which harness_mj_version reports so the loader can refuse a mismatch.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdlib.h>
#include <string.h>

#include <mujoco/mujoco.h>

#if defined(_WIN32)
#define HARNESS_EXPORT __declspec(dllexport)
#else
#define HARNESS_EXPORT __attribute__((visibility("default")))
#endif

_Static_assert(sizeof(mjtNum) == sizeof(double), "MuJoCo built with single-precision mjtNum");

typedef void (*harness_error_fn)(const char* msg, ...);
/* Rows i .. i + 3 of y = D v in the rows-of-4 order: lane l of row r fma-accumulates
 * D_rj v_j over j = l mod 4, j < nb, then (l0 + l2) + (l1 + l3). */
typedef void (*rows4_fn)(const double* a, int n, int nb, const double* v, double* y);

/* Largest n: OpenBLAS's column block is 2048, and y lives on the C stack (16 kB; MuJoCo
 * may step several mjData in parallel threads, so there is no shared scratch). */
enum { MAX_DOF = 2047 };

static void rows4_portable(const double* a, int n, int nb, const double* v, double* y) {
  for (int r = 0; r < 4; r++, a += n) {
    double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
    for (int j = 0; j < nb; j += 4) {
      s0 = fma(a[j], v[j], s0);
      s1 = fma(a[j + 1], v[j + 1], s1);
      s2 = fma(a[j + 2], v[j + 2], s2);
      s3 = fma(a[j + 3], v[j + 3], s3);
    }
    y[r] = 0.0 + ((s0 + s2) + (s1 + s3));
  }
}

#if (defined(__GNUC__) || defined(__clang__)) && defined(__x86_64__)
#define HARNESS_AVX2 1
#include <immintrin.h>

/* The same as rows4_portable, one 4-lane register per row (OpenBLAS's own layout):
 * 2.6x faster than the scalar lanes (110 vs 285 ns for n = 36, measured). */
__attribute__((target("avx2,fma")))
static void rows4_avx2(const double* a, int n, int nb, const double* v, double* y) {
  __m256d s0 = _mm256_setzero_pd(), s1 = s0, s2 = s0, s3 = s0;
  for (int j = 0; j < nb; j += 4) {
    const __m256d vj = _mm256_loadu_pd(v + j);
    s0 = _mm256_fmadd_pd(_mm256_loadu_pd(a + j), vj, s0);
    s1 = _mm256_fmadd_pd(_mm256_loadu_pd(a + n + j), vj, s1);
    s2 = _mm256_fmadd_pd(_mm256_loadu_pd(a + 2 * n + j), vj, s2);
    s3 = _mm256_fmadd_pd(_mm256_loadu_pd(a + 3 * n + j), vj, s3);
  }
  const __m256d s[4] = {s0, s1, s2, s3};
  for (int r = 0; r < 4; r++) {
    double l[4];
    _mm256_storeu_pd(l, s[r]);
    y[r] = 0.0 + ((l[0] + l[2]) + (l[1] + l[3]));
  }
}
#endif

/* rows4_avx2 where the CPU has AVX2 and FMA, else rows4_portable (libm's fma on x86-64). */
static rows4_fn pick_rows4(void) {
#ifdef HARNESS_AVX2
  __builtin_cpu_init();
  if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) {
    return rows4_avx2;
  }
#endif
  return rows4_portable;
}

/* The process's one damping matrix (see the top comment). */
static double* g_d = NULL;           /* D, row-major */
static int g_n = 0;                  /* D is g_n x g_n; must equal mjModel.nv */
static harness_error_fn g_error = NULL;
static rows4_fn g_rows4 = NULL;      /* the kernel for this CPU, picked by harness_damping_set */

/* mjVERSION_HEADER of the headers this file was compiled against. */
HARNESS_EXPORT int harness_mj_version(void) {
  return mjVERSION_HEADER;
}

/* The largest n harness_damping_set accepts. */
HARNESS_EXPORT int harness_damping_max_dof(void) {
  return MAX_DOF;
}

/* Copy D (n x n, row-major) into the slot. error (normally mju_error) reports
 * a model whose nv differs from n. Returns 0, -1 if n is outside 1..MAX_DOF, or -2
 * if out of memory (the slot is then empty). Call only while harness_passive is not
 * installed. */
HARNESS_EXPORT int harness_damping_set(const double* d, int n, harness_error_fn error) {
  free(g_d);
  g_d = NULL;
  g_n = 0;
  g_error = error;
  if (n < 1 || n > MAX_DOF) {
    return -1;
  }
  double* copy = malloc((size_t)n * (size_t)n * sizeof(double));
  if (!copy) {
    return -2;
  }
  memcpy(copy, d, (size_t)n * (size_t)n * sizeof(double));
  g_rows4 = pick_rows4();
  g_d = copy;
  g_n = n;
  return 0;
}

/* Empty the slot. Call only after harness_passive was removed. */
HARNESS_EXPORT void harness_damping_clear(void) {
  free(g_d);
  g_d = NULL;
  g_n = 0;
  g_error = NULL;
}

/* y = D v in OpenBLAS's dgemv_t order (see the top comment); nb = n - n mod 4. */
static void damping_product(rows4_fn rows4, const double* dm, int n, const double* v, double* y) {
  const int nb = n & ~3;
  int i = 0;
  for (; i < nb; i += 4) {
    rows4(dm + (size_t)i * n, n, nb, v, y + i);
  }
  if ((n - nb) & 2) {  /* two rows: two lanes, rounded products */
    for (const int end = i + 2; i < end; i++) {
      const double* a = dm + (size_t)i * n;
      double s0 = 0.0, s1 = 0.0;
      for (int j = 0; j < nb; j += 2) {
        s0 += a[j] * v[j];
        s1 += a[j + 1] * v[j + 1];
      }
      y[i] = 0.0 + (s0 + s1);
    }
  }
  if ((n - nb) & 1) {  /* last row: four lanes, rounded products */
    const double* a = dm + (size_t)i * n;
    double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
    for (int j = 0; j < nb; j += 4) {
      s0 += a[j] * v[j];
      s1 += a[j + 1] * v[j + 1];
      s2 += a[j + 2] * v[j + 2];
      s3 += a[j + 3] * v[j + 3];
    }
    y[i] = 0.0 + ((s0 + s2) + (s1 + s3));
  }
  switch (n - nb) {  /* leftover columns, every row */
    case 1:
      for (i = 0; i < n; i++) {
        y[i] = fma(dm[(size_t)i * n + nb], v[nb], y[i]);
      }
      break;
    case 2:
      for (i = 0; i < n; i++) {
        const double* a = dm + (size_t)i * n + nb;
        y[i] += fma(a[0], v[nb], a[1] * v[nb + 1]);
      }
      break;
    case 3:
      for (i = 0; i < n; i++) {
        const double* a = dm + (size_t)i * n + nb;
        y[i] += fma(a[2], v[nb + 2], fma(a[0], v[nb], a[1] * v[nb + 1]));
      }
      break;
  }
}

/* The mjcb_passive callback: d->qfrc_passive -= D d->qvel. */
HARNESS_EXPORT void harness_passive(const mjModel* m, mjData* d) {
  const int n = g_n;
  if (m->nv != n || !g_d) {
    /* also reached when MuJoCo compiles another model while the callback is installed */
    if (g_error) {
      g_error("harness_passive: model has nv = %d but the damping matrix is %d x %d", m->nv, n, n);
    }
    return;
  }
  double y[MAX_DOF];
  damping_product(g_rows4, g_d, n, d->qvel, y);
  double* f = d->qfrc_passive;
  for (int i = 0; i < n; i++) {
    f[i] -= y[i];
  }
}

static struct PyModuleDef damping_module = {
  PyModuleDef_HEAD_INIT, "_damping",
  "Native mjcb_passive callback for the modal damping matrix (used through ctypes by harness.sim.plant).",
  0, NULL, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__damping(void) {
  return PyModuleDef_Init(&damping_module);
}
