/* bp_harness.c: drive the CasADi-generated functions of generated/ through their C API.
 *
 * Built by tests/codegen/test_generated_c.py together with generated/bellowpair_gen.c under
 * -fsanitize=address,undefined.  Plain C99, and no heap: every buffer is static.
 *
 * Reads stdin line by line.  Each line is one of
 *
 *   NAME v...      call function NAME (registry name, or its index in BP_FUNCTION_TABLE)
 *                  with the values of all its inputs, in port order, each input as its nnz
 *                  values (the parameter vector is 16 values); prints the outputs, %.17g,
 *                  space separated, one line per call;
 *   describe       prints, per function, what its C API reports (ports, sizes, work);
 *   version        prints the CasADi version and type sizes the C was generated with;
 *   canary         calls a function with a too-short parameter buffer (must be caught);
 *   # ...          a comment (blank lines are skipped too).
 *
 * Buffers are right-aligned in their own static arrays: an input of nnz n lives in the last
 * n elements of a dedicated array, so one element past its end is in the sanitizer's redzone
 * and any overrun by the generated code is reported.  Outputs are pre-filled with NaN, so an
 * output the code forgets to write cannot pass for a right value.  Any error goes to stderr
 * and exits non-zero.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "bellowpair_registry.h"

#define MAX_PORTS 48
#define MAX_NNZ 64
#define CAP_ARG 64
#define CAP_RES 64
#define CAP_IW 256
#define CAP_W 4096
#define LINE_CAP 16384

typedef int (*eval_t)(const casadi_real **, casadi_real **, casadi_int *, casadi_real *, int);
typedef int (*work_t)(casadi_int *, casadi_int *, casadi_int *, casadi_int *);
typedef casadi_int (*count_t)(void);
typedef const casadi_int *(*sparsity_t)(casadi_int);
typedef const char *(*name_t)(casadi_int);
typedef int (*checkout_t)(void);
typedef void (*release_t)(int);
typedef void (*ref_t)(void);

typedef struct {
  const char *name;
  eval_t eval;
  work_t work;
  count_t n_in, n_out;
  sparsity_t sparsity_in, sparsity_out;
  name_t name_in, name_out;
  checkout_t checkout;
  release_t release;
  ref_t incref, decref;
  int reg_n_in, reg_n_out, params_index;
  long long sz_macros[4]; /* NAME_SZ_ARG, _SZ_RES, _SZ_IW, _SZ_W from the header */
} entry_t;

#define ENTRY(name, sym, nin, nout, pidx)                                                     \
  {#name, sym, sym##_work, sym##_n_in, sym##_n_out, sym##_sparsity_in, sym##_sparsity_out,   \
   sym##_name_in, sym##_name_out, sym##_checkout, sym##_release, sym##_incref, sym##_decref, \
   nin, nout, pidx, {sym##_SZ_ARG, sym##_SZ_RES, sym##_SZ_IW, sym##_SZ_W}},
static const entry_t table[] = {BP_FUNCTION_TABLE(ENTRY)};
#undef ENTRY
#define N_TABLE ((int)(sizeof(table) / sizeof(table[0])))

/* One static array per port, so that the sanitizer puts a redzone after each of them. */
/* (The host loop's cycle has the most: 6 N + 28 inputs, 40 for the pair.) */
#define PORTS_48(X) \
  X(00) X(01) X(02) X(03) X(04) X(05) X(06) X(07) X(08) X(09) X(10) X(11) X(12) X(13) X(14) \
  X(15) X(16) X(17) X(18) X(19) X(20) X(21) X(22) X(23) X(24) X(25) X(26) X(27) X(28) X(29) \
  X(30) X(31) X(32) X(33) X(34) X(35) X(36) X(37) X(38) X(39) X(40) X(41) X(42) X(43) X(44) \
  X(45) X(46) X(47)
#define DECLARE(k) static casadi_real in_##k[MAX_NNZ], out_##k[MAX_NNZ];
PORTS_48(DECLARE)
#undef DECLARE
#define IN_PTR(k) in_##k,
#define OUT_PTR(k) out_##k,
static casadi_real *const in_bufs[MAX_PORTS] = {PORTS_48(IN_PTR)};
static casadi_real *const out_bufs[MAX_PORTS] = {PORTS_48(OUT_PTR)};

static const casadi_real *arg_buf[CAP_ARG];
static casadi_real *res_buf[CAP_RES];
static casadi_int iw_buf[CAP_IW];
static casadi_real w_buf[CAP_W];
static char line[LINE_CAP];
static long lineno = 0;

static void die(const char *what, const char *detail) {
  fprintf(stderr, "bp_harness: line %ld: %s%s%s\n", lineno, what, detail ? ": " : "",
          detail ? detail : "");
  exit(2);
}

/* Number of structural non-zeros of a CasADi sparsity pattern (ccs; dense abbreviated). */
static casadi_int nnz_of(const casadi_int *sp) {
  if (sp == NULL) die("sparsity pattern is NULL", NULL);
  if (sp[2] == 1) return sp[0] * sp[1]; /* dense: nrow, ncol, 1 */
  return sp[2 + sp[1]];                 /* colind[ncol] */
}

static const entry_t *lookup(const char *token) {
  char *end = NULL;
  long idx = strtol(token, &end, 10);
  if (end != token && *end == '\0') {
    if (idx < 0 || idx >= N_TABLE) die("function index out of range", token);
    return &table[idx];
  }
  for (int i = 0; i < N_TABLE; i++)
    if (strcmp(table[i].name, token) == 0) return &table[i];
  die("unknown function", token);
  return NULL;
}

static void query_work(const entry_t *e, casadi_int sz[4]) {
  if (e->work(&sz[0], &sz[1], &sz[2], &sz[3]) != 0) die("work query failed", e->name);
  static const casadi_int cap[4] = {CAP_ARG, CAP_RES, CAP_IW, CAP_W};
  for (int k = 0; k < 4; k++)
    if (sz[k] < 0 || sz[k] > cap[k]) die("work size does not fit the static buffers", e->name);
  if (sz[0] < e->n_in() || sz[1] < e->n_out()) die("sz_arg/sz_res below n_in/n_out", e->name);
}

static void describe(void) {
  printf("n_functions %d %d\n", N_TABLE, BP_N_FUNCTIONS);
  for (int i = 0; i < N_TABLE; i++) {
    const entry_t *e = &table[i];
    casadi_int sz[4];
    query_work(e, sz);
    printf("function %d %s %lld %lld %d %d %d\n", i, e->name, (long long)e->n_in(),
           (long long)e->n_out(), e->reg_n_in, e->reg_n_out, e->params_index);
    printf("work %lld %lld %lld %lld macros %lld %lld %lld %lld\n", (long long)sz[0],
           (long long)sz[1], (long long)sz[2], (long long)sz[3], e->sz_macros[0],
           e->sz_macros[1], e->sz_macros[2], e->sz_macros[3]);
    for (casadi_int k = 0; k < e->n_in(); k++) {
      const casadi_int *sp = e->sparsity_in(k);
      printf("in %s %lld %lld %lld\n", e->name_in(k), (long long)sp[0], (long long)sp[1],
             (long long)nnz_of(sp));
    }
    for (casadi_int k = 0; k < e->n_out(); k++) {
      const casadi_int *sp = e->sparsity_out(k);
      printf("out %s %lld %lld %lld\n", e->name_out(k), (long long)sp[0], (long long)sp[1],
             (long long)nnz_of(sp));
    }
  }
}

static void version(void) {
  int major = -1, minor = -1, patch = -1;
  bellowpair_gen_casadi_version(&major, &minor, &patch);
  printf("casadi %d.%d.%d registry %s int_size %d real_size %d n_params %d\n", major, minor,
         patch, BP_CASADI_VERSION, bellowpair_gen_casadi_int_size(),
         bellowpair_gen_casadi_real_size(), BP_N_PARAMS);
}

static void call(const entry_t *e, char *rest) {
  casadi_int sz[4];
  query_work(e, sz);
  casadi_int n_in = e->n_in(), n_out = e->n_out();
  if (n_in > MAX_PORTS || n_out > MAX_PORTS) die("too many ports", e->name);
  if (n_in != e->reg_n_in || n_out != e->reg_n_out) die("C API disagrees with registry", e->name);

  const casadi_real **arg = &arg_buf[CAP_ARG - sz[0]];
  casadi_real **res = &res_buf[CAP_RES - sz[1]];
  casadi_int *iw = &iw_buf[CAP_IW - sz[2]];
  casadi_real *w = &w_buf[CAP_W - sz[3]];
  for (casadi_int k = 0; k < sz[0]; k++) arg[k] = NULL;
  for (casadi_int k = 0; k < sz[1]; k++) res[k] = NULL;
  for (casadi_int k = 0; k < sz[2]; k++) iw[k] = -1; /* garbage, as uninitialised work is */
  for (casadi_int k = 0; k < sz[3]; k++) w[k] = NAN;

  char *p = rest;
  for (casadi_int i = 0; i < n_in; i++) {
    casadi_int n = nnz_of(e->sparsity_in(i));
    if (n < 0 || n > MAX_NNZ) die("input too large", e->name_in(i));
    casadi_real *data = &in_bufs[i][MAX_NNZ - n];
    for (casadi_int k = 0; k < n; k++) {
      char *end = NULL;
      data[k] = strtod(p, &end);
      if (end == p) die("missing or malformed input value for", e->name_in(i));
      p = end;
    }
    arg[i] = data;
  }
  p += strspn(p, " \t\r\n");
  if (*p != '\0') die("too many input values", p);
  for (casadi_int i = 0; i < n_out; i++) {
    casadi_int n = nnz_of(e->sparsity_out(i));
    if (n < 0 || n > MAX_NNZ) die("output too large", e->name_out(i));
    res[i] = &out_bufs[i][MAX_NNZ - n];
    for (casadi_int k = 0; k < n; k++) res[i][k] = NAN;
  }

  e->incref();
  int mem = e->checkout();
  if (mem < 0) die("checkout failed", e->name);
  int flag = e->eval(arg, res, iw, w, mem);
  e->release(mem);
  e->decref();
  if (flag != 0) die("evaluation returned non-zero", e->name);

  const char *sep = "";
  for (casadi_int i = 0; i < n_out; i++) {
    casadi_int n = nnz_of(e->sparsity_out(i));
    for (casadi_int k = 0; k < n; k++) {
      printf("%s%.17g", sep, res[i][k]);
      sep = " ";
    }
  }
  printf("\n");
}

static void canary(void) {
  /* Deliberately undersized: give the first function that takes the parameter vector a
   * 1-element parameter buffer (laid out like every input, at the end of its array).  The
   * generated code reads params[1..], past the buffer, and the sanitizer build must abort:
   * this shows that the layout above catches overruns by the generated code. */
  for (int i = 0; i < N_TABLE; i++) {
    const entry_t *e = &table[i];
    if (e->params_index < 0) continue;
    casadi_int sz[4];
    query_work(e, sz);
    const casadi_real **arg = &arg_buf[CAP_ARG - sz[0]];
    casadi_real **res = &res_buf[CAP_RES - sz[1]];
    for (casadi_int k = 0; k < sz[0]; k++) arg[k] = NULL;
    for (casadi_int k = 0; k < e->n_in(); k++) {
      in_bufs[k][MAX_NNZ - 1] = 1e-3;
      arg[k] = &in_bufs[k][MAX_NNZ - 1];
    }
    for (casadi_int k = 0; k < e->n_out(); k++) res[k] = &out_bufs[k][MAX_NNZ - 1];
    int flag = e->eval(arg, res, &iw_buf[CAP_IW - sz[2]], &w_buf[CAP_W - sz[3]], 0);
    printf("canary not caught (%s returned %d)\n", e->name, flag);
    return;
  }
  die("no function takes a parameter vector", NULL);
}

int main(void) {
  while (fgets(line, sizeof line, stdin) != NULL) {
    lineno++;
    if (strchr(line, '\n') == NULL && !feof(stdin)) die("line too long", NULL);
    char *p = line + strspn(line, " \t\r\n");
    if (*p == '\0' || *p == '#') continue;
    size_t len = strcspn(p, " \t\r\n");
    char *rest = p + len;
    if (*rest != '\0') *rest++ = '\0';
    if (strcmp(p, "describe") == 0)
      describe();
    else if (strcmp(p, "version") == 0)
      version();
    else if (strcmp(p, "canary") == 0)
      canary();
    else
      call(lookup(p), rest);
  }
  if (ferror(stdin)) die("read error", NULL);
  if (fflush(stdout) != 0) die("write error", NULL);
  return 0;
}
