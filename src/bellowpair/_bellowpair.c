/* _bellowpair: a thin CPython wrapper over the CasADi-generated C in generated/.
 *
 * One type, Function: a generated function with its runtime parameter vector bound once and
 * an allowed range for each scalar input.  eval(*floats) checks every input (finite, inside
 * its range) before calling the generated code, checks every output is finite, and returns a
 * tuple of floats.  Work arrays are allocated once, at construction; a call allocates only
 * its result tuple.  The generated code itself never allocates.
 *
 * Generic in the model's number of actuators N = BP_N_ACT (bellowpair_registry.h): the
 * closed-loop state is (x, p, P1..PN, F_hat), the plant's (x, p, P1..PN).  The module's name
 * is BP_MODULE (default _bellowpair, the installed bellowpair._bellowpair); an extension
 * built on demand for another model (bellowpair.extensions) is compiled with
 * -DBP_MODULE=_bp_<model name>, so that several models' extensions load side by side.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#include "bellowpair_registry.h"

#define BP_STR_(a) #a
#define BP_STR(a) BP_STR_(a)
#define BP_CAT_(a, b) a##b
#define BP_CAT(a, b) BP_CAT_(a, b)

#ifndef BP_MODULE
#define BP_MODULE _bellowpair
#define BP_MODULE_QUALNAME "bellowpair._bellowpair"
#endif
#ifndef BP_MODULE_QUALNAME
#define BP_MODULE_QUALNAME BP_STR(BP_MODULE)
#endif

#if !defined(BP_N_ACT) || !defined(BP_MODEL_NAME)
#error "bellowpair_registry.h names neither N nor the model: regenerate it (make generate)"
#endif

#define BP_CL_N (BP_N_ACT + 3)    /* (x, p, P1..PN, F_hat) */
#define BP_PLANT_N (BP_N_ACT + 2) /* (x, p, P1..PN) */
#define BP_DOPRI5_MAX_N BP_CL_N
#include "_dopri5.h"

/* Every array below is sized at compile time from the generated sizes: the registry's port
 * counts (BP_N_IN_<name>, BP_N_OUT_<name>, BP_MAX_N_IN, BP_MAX_N_OUT) and CasADi's work
 * sizes (<c_symbol>_SZ_ARG, _SZ_RES, _SZ_IW, _SZ_W); a generated/ that no longer fits the
 * code fails to compile.  At import, every function's <c_symbol>_work() is checked against
 * its SZ_ macros (they can disagree for some CasADi options; see casadi issue #3697). */
#define BP_MAX2(a, b) ((a) > (b) ? (a) : (b))

/* Each table entry's ports fit the Function type's arrays and match the registry macros. */
#define BP_PORTS_FIT(name, sym, nin, nout, pidx)                                            \
    _Static_assert(nin == BP_N_IN_##name && nout == BP_N_OUT_##name && nin <= BP_MAX_N_IN &&  \
                       nout <= BP_MAX_N_OUT && sym##_SZ_ARG >= nin && sym##_SZ_RES >= nout,  \
                   #name ": ports or work sizes do not fit the wrapper's arrays");
BP_FUNCTION_TABLE(BP_PORTS_FIT)
#undef BP_PORTS_FIT

typedef int (*bp_eval_t)(const casadi_real **, casadi_real **, casadi_int *, casadi_real *, int);
typedef int (*bp_work_t)(casadi_int *, casadi_int *, casadi_int *, casadi_int *);
typedef const casadi_int *(*bp_sparsity_t)(casadi_int);
typedef const char *(*bp_name_t)(casadi_int);

typedef struct {
    const char *name;
    bp_eval_t eval;
    bp_work_t work;
    bp_sparsity_t sparsity_in, sparsity_out;
    bp_name_t name_in, name_out;
    int n_in, n_out, params_index;
    casadi_int sz_arg, sz_res, sz_iw, sz_w; /* the header's SZ_ macros */
} bp_entry;

#define BP_ENTRY(name, sym, nin, nout, pidx) \
    {#name, sym, sym##_work, sym##_sparsity_in, sym##_sparsity_out, sym##_name_in, \
     sym##_name_out, nin, nout, pidx, sym##_SZ_ARG, sym##_SZ_RES, sym##_SZ_IW, sym##_SZ_W},
static const bp_entry bp_table[] = {BP_FUNCTION_TABLE(BP_ENTRY)};
#undef BP_ENTRY

typedef struct {
    PyObject_HEAD
    const bp_entry *entry;
    int n_scalar; /* inputs other than the parameter vector */
    double params[BP_N_PARAMS];
    double lo[BP_MAX_N_IN], hi[BP_MAX_N_IN];
    char lo_closed[BP_MAX_N_IN], hi_closed[BP_MAX_N_IN];
    PyObject *names;  /* tuple of str, one per scalar input */
    PyObject *units;  /* tuple of str */
    PyObject *envelope_error;   /* callable(name, value, lo, hi, unit, lo_closed, hi_closed) */
    PyObject *evaluation_error; /* exception class */
    const casadi_real **arg;
    casadi_real **res;
    casadi_int *iw;
    casadi_real *w;
    double in[BP_MAX_N_IN];
    double out[BP_MAX_N_OUT];
} BPFunction;

/* A new tuple of n floats, or NULL with the exception set. */
static PyObject *tuple_of_doubles(const double *v, Py_ssize_t n) {
    PyObject *t = PyTuple_New(n);
    if (t == NULL) return NULL;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *f = PyFloat_FromDouble(v[i]);
        if (f == NULL) {
            Py_DECREF(t);
            return NULL;
        }
        PyTuple_SET_ITEM(t, i, f);
    }
    return t;
}

static int sparsity_is_dense(const casadi_int *sp, casadi_int nrow, casadi_int ncol) {
    /* CasADi's compressed column storage: nrow, ncol, colind[ncol + 1], row[nnz]; a dense
     * pattern is abbreviated to nrow, ncol, 1 (a full colind always starts with 0). */
    if (sp == NULL || sp[0] != nrow || sp[1] != ncol) return 0;
    return sp[2] == 1 || sp[2 + ncol] == nrow * ncol;
}

static void BPFunction_dealloc(BPFunction *self) {
    Py_XDECREF(self->names);
    Py_XDECREF(self->units);
    Py_XDECREF(self->envelope_error);
    Py_XDECREF(self->evaluation_error);
    PyMem_Free((void *)self->arg);
    PyMem_Free(self->res);
    PyMem_Free(self->iw);
    PyMem_Free(self->w);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int BPFunction_set_params_from(BPFunction *self, const bp_entry *entry,
                                      PyObject *params) {
    if (entry->params_index < 0) {
        if (params != Py_None) {
            PyErr_Format(PyExc_ValueError, "%s takes no parameter vector; pass None",
                         entry->name);
            return -1;
        }
        return 0;
    }
    PyObject *seq = PySequence_Fast(params, "params must be a sequence of floats");
    if (seq == NULL) return -1;
    if (PySequence_Fast_GET_SIZE(seq) != BP_N_PARAMS) {
        PyErr_Format(PyExc_ValueError, "params has %zd entries, %s needs %d",
                     PySequence_Fast_GET_SIZE(seq), entry->name, BP_N_PARAMS);
        Py_DECREF(seq);
        return -1;
    }
    for (Py_ssize_t i = 0; i < BP_N_PARAMS; i++) {
        double v = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(seq, i));
        if (v == -1.0 && PyErr_Occurred()) {
            Py_DECREF(seq);
            return -1;
        }
        if (!isfinite(v)) {
            PyErr_Format(PyExc_ValueError, "params[%zd] = %R is not finite", i,
                         PySequence_Fast_GET_ITEM(seq, i));
            Py_DECREF(seq);
            return -1;
        }
        self->params[i] = v;
    }
    Py_DECREF(seq);
    return 0;
}

/* Function(name, params, bounds, envelope_error, evaluation_error)
 * bounds: sequence, one per scalar input, of (name, unit, lo, hi, lo_closed, hi_closed). */
static int BPFunction_init(BPFunction *self, PyObject *args, PyObject *kwds) {
    static char *kwlist[] = {"name", "params", "bounds", "envelope_error", "evaluation_error",
                             NULL};
    const char *name;
    PyObject *params, *bounds, *env_err, *eval_err;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "sOOOO", kwlist, &name, &params, &bounds,
                                     &env_err, &eval_err))
        return -1;
    /* A failed (re-)initialisation must leave an object whose eval refuses to run, never one
     * whose entry disagrees with its work arrays: entry is published only at the end. */
    self->entry = NULL;
    const bp_entry *entry = NULL;
    for (size_t i = 0; i < sizeof(bp_table) / sizeof(bp_table[0]); i++)
        if (strcmp(bp_table[i].name, name) == 0) entry = &bp_table[i];
    if (entry == NULL) {
        PyErr_Format(PyExc_ValueError, "generated function '%s' is not in this extension", name);
        return -1;
    }
    self->n_scalar = entry->n_in - (entry->params_index >= 0 ? 1 : 0);
    for (int i = 0; i < entry->n_in; i++) {
        casadi_int rows = (i == entry->params_index) ? BP_N_PARAMS : 1;
        if (!sparsity_is_dense(entry->sparsity_in(i), rows, 1)) {
            PyErr_Format(PyExc_RuntimeError, "%s input %d is not a dense %d-vector", name, i,
                         (int)rows);
            return -1;
        }
    }
    for (int i = 0; i < entry->n_out; i++) {
        if (!sparsity_is_dense(entry->sparsity_out(i), 1, 1)) {
            PyErr_Format(PyExc_RuntimeError, "%s output %d is not a dense scalar", name, i);
            return -1;
        }
    }
    if (BPFunction_set_params_from(self, entry, params) < 0) return -1;

    PyObject *seq = PySequence_Fast(bounds, "bounds must be a sequence");
    if (seq == NULL) return -1;
    if (PySequence_Fast_GET_SIZE(seq) != self->n_scalar) {
        PyErr_Format(PyExc_ValueError, "%s needs %d bounds, got %zd", name, self->n_scalar,
                     PySequence_Fast_GET_SIZE(seq));
        Py_DECREF(seq);
        return -1;
    }
    PyObject *names = PyTuple_New(self->n_scalar), *units = PyTuple_New(self->n_scalar);
    if (names == NULL || units == NULL) goto fail;
    for (int i = 0; i < self->n_scalar; i++) {
        PyObject *bname, *bunit, *item = PySequence_Fast_GET_ITEM(seq, i);
        int loc, hic;
        if (!PyTuple_Check(item)) {
            PyErr_Format(PyExc_TypeError,
                         "%s: bounds[%d] must be a tuple (name, unit, lo, hi, lo_closed, "
                         "hi_closed), not %.100s",
                         name, i, Py_TYPE(item)->tp_name);
            goto fail;
        }
        if (!PyArg_ParseTuple(item, "UUddpp", &bname, &bunit, &self->lo[i], &self->hi[i],
                              &loc, &hic))
            goto fail;
        self->lo_closed[i] = (char)loc;
        self->hi_closed[i] = (char)hic;
        Py_INCREF(bname);
        PyTuple_SET_ITEM(names, i, bname);
        Py_INCREF(bunit);
        PyTuple_SET_ITEM(units, i, bunit);
    }
    Py_DECREF(seq);
    Py_XSETREF(self->names, names);
    Py_XSETREF(self->units, units);
    Py_INCREF(env_err);
    Py_XSETREF(self->envelope_error, env_err);
    Py_INCREF(eval_err);
    Py_XSETREF(self->evaluation_error, eval_err);

    casadi_int sz_arg = 0, sz_res = 0, sz_iw = 0, sz_w = 0;
    if (entry->work(&sz_arg, &sz_res, &sz_iw, &sz_w) != 0) {
        PyErr_Format(PyExc_RuntimeError, "%s_work failed", name);
        return -1;
    }
    if (sz_arg < entry->n_in) sz_arg = entry->n_in;
    if (sz_res < entry->n_out) sz_res = entry->n_out;
    PyMem_Free((void *)self->arg);
    PyMem_Free(self->res);
    PyMem_Free(self->iw);
    PyMem_Free(self->w);
    self->arg = PyMem_Calloc((size_t)sz_arg, sizeof(casadi_real *));
    self->res = PyMem_Calloc((size_t)sz_res, sizeof(casadi_real *));
    self->iw = PyMem_Calloc((size_t)(sz_iw > 0 ? sz_iw : 1), sizeof(casadi_int));
    self->w = PyMem_Calloc((size_t)(sz_w > 0 ? sz_w : 1), sizeof(casadi_real));
    if (!self->arg || !self->res || !self->iw || !self->w) {
        PyErr_NoMemory();
        return -1;
    }
    for (int i = 0, k = 0; i < entry->n_in; i++)
        self->arg[i] = (i == entry->params_index) ? self->params : &self->in[k++];
    for (int i = 0; i < entry->n_out; i++) self->res[i] = &self->out[i];
    self->entry = entry;
    return 0;
fail:
    Py_DECREF(seq);
    Py_XDECREF(names);
    Py_XDECREF(units);
    return -1;
}

static PyObject *raise_envelope(BPFunction *self, int i, double value) {
    PyObject *exc = PyObject_CallFunction(
        self->envelope_error, "OdddOOO", PyTuple_GET_ITEM(self->names, i), value, self->lo[i],
        self->hi[i], PyTuple_GET_ITEM(self->units, i), self->lo_closed[i] ? Py_True : Py_False,
        self->hi_closed[i] ? Py_True : Py_False);
    if (exc != NULL) {
        PyErr_SetObject((PyObject *)Py_TYPE(exc), exc);
        Py_DECREF(exc);
    }
    return NULL;
}

static PyObject *BPFunction_eval(BPFunction *self, PyObject *const *args, Py_ssize_t nargs) {
    if (self->entry == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "Function is not initialised");
        return NULL;
    }
    if (nargs != self->n_scalar) {
        PyErr_Format(PyExc_TypeError, "%s takes %d inputs (%R), got %zd", self->entry->name,
                     self->n_scalar, self->names, nargs);
        return NULL;
    }
    for (Py_ssize_t i = 0; i < nargs; i++) {
        double v = PyFloat_AsDouble(args[i]);
        if (v == -1.0 && PyErr_Occurred()) return NULL;
        int ok = isfinite(v) && (self->lo_closed[i] ? v >= self->lo[i] : v > self->lo[i]) &&
                 (self->hi_closed[i] ? v <= self->hi[i] : v < self->hi[i]);
        if (!ok) return raise_envelope(self, (int)i, v);
        self->in[i] = v;
    }
    if (self->entry->eval(self->arg, self->res, self->iw, self->w, 0) != 0) {
        PyErr_Format(self->evaluation_error, "%s: generated code returned an error",
                     self->entry->name);
        return NULL;
    }
    for (int i = 0; i < self->entry->n_out; i++) {
        if (!isfinite(self->out[i])) {
            PyObject *value = PyFloat_FromDouble(self->out[i]);
            PyObject *inputs = value == NULL ? NULL : tuple_of_doubles(self->in, self->n_scalar);
            if (inputs != NULL)
                PyErr_Format(self->evaluation_error,
                             "%s: output %s = %R is not finite for inputs %R = %R",
                             self->entry->name, self->entry->name_out(i), value, self->names,
                             inputs);
            Py_XDECREF(value);
            Py_XDECREF(inputs);
            return NULL;
        }
    }
    return tuple_of_doubles(self->out, self->entry->n_out);
}

static PyObject *BPFunction_get_params(BPFunction *self, void *closure) {
    if (self->entry == NULL || self->entry->params_index < 0) Py_RETURN_NONE;
    return tuple_of_doubles(self->params, BP_N_PARAMS);
}

static PyObject *BPFunction_get_name(BPFunction *self, void *closure) {
    if (self->entry == NULL) Py_RETURN_NONE;
    return PyUnicode_FromString(self->entry->name);
}

static PyObject *ports(BPFunction *self, int out) {
    if (self->entry == NULL) Py_RETURN_NONE;
    int n = out ? self->entry->n_out : self->entry->n_in;
    PyObject *t = PyTuple_New(n);
    if (t == NULL) return NULL;
    for (int i = 0; i < n; i++) {
        const char *s = out ? self->entry->name_out(i) : self->entry->name_in(i);
        PyObject *u = PyUnicode_FromString(s ? s : "");
        if (u == NULL) {
            Py_DECREF(t);
            return NULL;
        }
        PyTuple_SET_ITEM(t, i, u);
    }
    return t;
}

static PyObject *BPFunction_get_inputs(BPFunction *self, void *c) { return ports(self, 0); }
static PyObject *BPFunction_get_outputs(BPFunction *self, void *c) { return ports(self, 1); }

static PyMethodDef BPFunction_methods[] = {
    {"eval", (PyCFunction)(void (*)(void))BPFunction_eval, METH_FASTCALL,
     "eval(*inputs) -> tuple of float outputs (inputs checked against their bounds)"},
    {NULL, NULL, 0, NULL}};

static PyGetSetDef BPFunction_getset[] = {
    {"params", (getter)BPFunction_get_params, NULL, "the bound parameter vector", NULL},
    {"name", (getter)BPFunction_get_name, NULL, "short name of the generated function", NULL},
    {"input_names", (getter)BPFunction_get_inputs, NULL, "CasADi input names", NULL},
    {"output_names", (getter)BPFunction_get_outputs, NULL, "CasADi output names", NULL},
    {NULL, NULL, NULL, NULL, NULL}};

static PyTypeObject BPFunctionType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = BP_MODULE_QUALNAME ".Function",
    .tp_basicsize = sizeof(BPFunction),
    .tp_dealloc = (destructor)BPFunction_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "A generated function with bound parameters and checked inputs.",
    .tp_methods = BPFunction_methods,
    .tp_getset = BPFunction_getset,
    .tp_init = (initproc)BPFunction_init,
    .tp_new = PyType_GenericNew,
};

static PyObject *mod_function_names(PyObject *m, PyObject *unused) {
    size_t n = sizeof(bp_table) / sizeof(bp_table[0]);
    PyObject *t = PyTuple_New((Py_ssize_t)n);
    if (t == NULL) return NULL;
    for (size_t i = 0; i < n; i++) {
        PyObject *u = PyUnicode_FromString(bp_table[i].name);
        if (u == NULL) {
            Py_DECREF(t);
            return NULL;
        }
        PyTuple_SET_ITEM(t, (Py_ssize_t)i, u);
    }
    return t;
}

/* ---- the closed loop, integrated in C (bp_closed_loop + Dormand-Prince 5(4)) ---------- */

/* What the integrators pass to and expect from the functions they call (N = BP_N_ACT). */
_Static_assert(BP_N_ACT >= 1, "a model has at least one actuator");
_Static_assert(BP_N_IN_closed_loop == BP_N_ACT + 9 && BP_N_OUT_closed_loop == BP_CL_N,
               "bp_cl_rhs passes N + 9 inputs to bp_closed_loop (x, p, P1..PN, F_hat, x_star, "
               "F_0, F_x, F_t, F_v, params) and reads BP_CL_N rates");
_Static_assert(BP_N_IN_controller == BP_N_ACT + 5 && BP_N_OUT_controller == BP_N_ACT + 2,
               "bp_cl_rhs passes N + 5 inputs to bp_controller (x, xdot, P1..PN, F_hat, x_star, "
               "params) and reads N + 2 outputs (U1..UN, F_hat_dot, F_tilde)");
_Static_assert(BP_N_IN_plant == 2 * BP_N_ACT + 4 && BP_N_OUT_plant == BP_PLANT_N,
               "bp_eval_plant passes 2N + 4 inputs to bp_plant (x, p, P1..PN, U1..UN, F, params) "
               "and reads BP_PLANT_N rates");
_Static_assert(BP_N_IN_geometry == 2 && BP_N_OUT_geometry == 2 * BP_N_ACT + 1,
               "bp_velocity passes 2 inputs to bp_geometry and reads 2N + 1 outputs "
               "(M, V1..VN, A1..AN)");
_Static_assert(BP_CL_N <= BP_DOPRI5_MAX_N, "the closed loop has more states than bp_dopri5");

/* Work arrays shared by the functions the integrators call: the largest generated sizes
 * (at least 1: ISO C has no empty arrays). */
#define BP_INT_SZ_IW                                                                        \
    BP_MAX2(BP_MAX2(BP_MAX2(bp_closed_loop_SZ_IW, bp_controller_SZ_IW),                     \
                    BP_MAX2(bp_plant_SZ_IW, bp_geometry_SZ_IW)), 1)
#define BP_INT_SZ_W                                                                         \
    BP_MAX2(BP_MAX2(BP_MAX2(bp_closed_loop_SZ_W, bp_controller_SZ_W),                       \
                    BP_MAX2(bp_plant_SZ_W, bp_geometry_SZ_W)), 1)

typedef struct {
    const double *params;       /* the controller's model */
    const double *plant_params; /* the plant's (true) parameters; NULL: the same */
    double x_star, force[4];
    double x_lo, x_hi, p_lo, p_hi;
    int bad_index;    /* which state left the envelope (or -1: an output not finite) */
    double bad_value, bad_t;
    casadi_int iw[BP_INT_SZ_IW];
    casadi_real w[BP_INT_SZ_W];
} bp_cl_ctx;

/* The velocity p/M(x) of state y, with the geometry's mass. */
static int bp_velocity(const double *y, const double *params, casadi_int *iw, casadi_real *w,
                       double *xdot) {
    double geo[BP_N_OUT_geometry];
    const casadi_real *garg[bp_geometry_SZ_ARG] = {&y[0], params};
    casadi_real *gres[bp_geometry_SZ_RES] = {NULL};
    for (int i = 0; i < BP_N_OUT_geometry; i++) gres[i] = &geo[i];
    if (bp_geometry(garg, gres, iw, w, 0) != 0) return 3;
    *xdot = y[1] / geo[0];
    return 0;
}

/* Eq. (7) at state y (x, p, P1..PN) moving at xdot, with flows U (N of them) and the force
 * law F_0 + F_x x + F_t tanh(F_v xdot).  Shared by both integrators. */
static int bp_eval_plant(const double *y, double xdot, const double *U,
                         const double *force_coeffs, const double *params, casadi_int *iw,
                         casadi_real *w, double *dydt) {
    double force = force_coeffs[0] + force_coeffs[1] * y[0] +
                   force_coeffs[2] * tanh(force_coeffs[3] * xdot);
    const casadi_real *arg[bp_plant_SZ_ARG] = {NULL};
    casadi_real *res[bp_plant_SZ_RES] = {NULL};
    int k = 0;
    for (int i = 0; i < BP_PLANT_N; i++) arg[k++] = &y[i]; /* x, p, P1..PN */
    for (int j = 0; j < BP_N_ACT; j++) arg[k++] = &U[j];   /* U1..UN */
    arg[k++] = &force;
    arg[k] = params;
    for (int i = 0; i < BP_PLANT_N; i++) res[i] = &dydt[i];
    return bp_plant(arg, res, iw, w, 0) != 0 ? 3 : 0;
}

static int bp_cl_rhs(double t, const double *y, double *dydt, void *vctx) {
    bp_cl_ctx *c = (bp_cl_ctx *)vctx;
    /* The envelope on every stage: eq. (3)'s square roots would otherwise give NaN. */
    for (int i = 0; i < BP_CL_N; i++) {
        int ok = isfinite(y[i]);
        if (i == 0) ok = ok && y[i] > c->x_lo && y[i] < c->x_hi;
        if (i >= 2 && i < 2 + BP_N_ACT) ok = ok && y[i] >= c->p_lo && y[i] <= c->p_hi;
        if (!ok) {
            c->bad_index = i;
            c->bad_value = y[i];
            c->bad_t = t;
            return 1;
        }
    }
    if (c->plant_params == NULL) {
        const casadi_real *arg[bp_closed_loop_SZ_ARG] = {NULL};
        casadi_real *res[bp_closed_loop_SZ_RES] = {NULL};
        int k = 0;
        for (int i = 0; i < BP_CL_N; i++) arg[k++] = &y[i]; /* x, p, P1..PN, F_hat */
        arg[k++] = &c->x_star;
        for (int i = 0; i < 4; i++) arg[k++] = &c->force[i];
        arg[k] = c->params;
        for (int i = 0; i < BP_CL_N; i++) res[i] = &dydt[i];
        if (bp_closed_loop(arg, res, c->iw, c->w, 0) != 0) return 3;
    } else {
        /* Model mismatch: the controller measures the true velocity p/M_true and computes
         * with its own model; the plant evolves with the true parameters. */
        double xdot, ctl_out[BP_N_OUT_controller]; /* U1..UN, F_hat_dot, F_tilde */
        if (bp_velocity(y, c->plant_params, c->iw, c->w, &xdot) != 0) return 3;
        const casadi_real *carg[bp_controller_SZ_ARG] = {NULL};
        casadi_real *cres[bp_controller_SZ_RES] = {NULL};
        int k = 0;
        carg[k++] = &y[0];
        carg[k++] = &xdot;
        for (int j = 0; j < BP_N_ACT; j++) carg[k++] = &y[2 + j];
        carg[k++] = &y[BP_CL_N - 1]; /* F_hat */
        carg[k++] = &c->x_star;
        carg[k] = c->params;
        for (int i = 0; i < BP_N_OUT_controller; i++) cres[i] = &ctl_out[i];
        if (bp_controller(carg, cres, c->iw, c->w, 0) != 0) return 3;
        if (bp_eval_plant(y, xdot, ctl_out, c->force, c->plant_params, c->iw, c->w, dydt) != 0)
            return 3;
        dydt[BP_CL_N - 1] = ctl_out[BP_N_ACT]; /* F_hat_dot */
    }
    for (int i = 0; i < BP_CL_N; i++) {
        if (!isfinite(dydt[i])) {
            c->bad_index = -1;
            c->bad_value = dydt[i];
            c->bad_t = t;
            return 2;
        }
    }
    return 0;
}

static int parse_doubles(PyObject *obj, double *out, Py_ssize_t n, const char *what) {
    PyObject *seq = PySequence_Fast(obj, what);
    if (seq == NULL) return -1;
    if (PySequence_Fast_GET_SIZE(seq) != n) {
        PyErr_Format(PyExc_ValueError, "%s: expected %zd values, got %zd", what, n,
                     PySequence_Fast_GET_SIZE(seq));
        Py_DECREF(seq);
        return -1;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        out[i] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(seq, i));
        if (out[i] == -1.0 && PyErr_Occurred()) {
            Py_DECREF(seq);
            return -1;
        }
    }
    Py_DECREF(seq);
    return 0;
}

/* integrate_closed_loop(params, y0, x_star, force, t_out, rtol, atol, bounds, max_steps,
 *                       plant_params=None)
 * -> (status, rows, nfev, naccept, nreject, bad_index, bad_value, bad_t, t_reached, y)
 * status 0: rows holds len(t_out) tuples of the N + 3 states (x, p, P1..PN, F_hat); y is the
 * state at t_reached (the last accepted step), for diagnosing a failure.  y0 and atol have
 * N + 3 entries, bounds (x_lo, x_hi, P_lo, P_hi). */
static PyObject *mod_integrate_closed_loop(PyObject *m, PyObject *args) {
    PyObject *o_params, *o_y0, *o_force, *o_tout, *o_atol, *o_bounds, *o_plant = Py_None;
    double x_star, rtol;
    long max_steps;
    if (!PyArg_ParseTuple(args, "OOdOOdOOl|O", &o_params, &o_y0, &x_star, &o_force, &o_tout,
                          &rtol, &o_atol, &o_bounds, &max_steps, &o_plant))
        return NULL;
    bp_cl_ctx *ctx = PyMem_Calloc(1, sizeof(bp_cl_ctx));
    double params[BP_N_PARAMS], plant_params[BP_N_PARAMS], y[BP_CL_N], atol[BP_CL_N],
        bounds[4];
    if (ctx == NULL) return PyErr_NoMemory();
    if (o_plant != Py_None) {
        if (parse_doubles(o_plant, plant_params, BP_N_PARAMS, "plant_params") < 0) {
            PyMem_Free(ctx);
            return NULL;
        }
        ctx->plant_params = plant_params;
    }
    if (parse_doubles(o_params, params, BP_N_PARAMS, "params") < 0 ||
        parse_doubles(o_y0, y, BP_CL_N, "y0") < 0 ||
        parse_doubles(o_force, ctx->force, 4, "force") < 0 ||
        parse_doubles(o_atol, atol, BP_CL_N, "atol") < 0 ||
        parse_doubles(o_bounds, bounds, 4, "bounds") < 0) {
        PyMem_Free(ctx);
        return NULL;
    }
    PyObject *tseq = PySequence_Fast(o_tout, "t_out must be a sequence");
    if (tseq == NULL) {
        PyMem_Free(ctx);
        return NULL;
    }
    Py_ssize_t n_out = PySequence_Fast_GET_SIZE(tseq);
    double *t_out = PyMem_Malloc((size_t)(n_out > 0 ? n_out : 1) * sizeof(double));
    double *y_out = PyMem_Malloc((size_t)(n_out > 0 ? n_out : 1) * BP_CL_N * sizeof(double));
    if (t_out == NULL || y_out == NULL) {
        Py_DECREF(tseq);
        PyMem_Free(t_out);
        PyMem_Free(y_out);
        PyMem_Free(ctx);
        return PyErr_NoMemory();
    }
    for (Py_ssize_t i = 0; i < n_out; i++) {
        t_out[i] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(tseq, i));
        if ((t_out[i] == -1.0 && PyErr_Occurred()) || !isfinite(t_out[i]) ||
            (i > 0 && !(t_out[i] > t_out[i - 1]))) {
            if (!PyErr_Occurred())
                PyErr_Format(PyExc_ValueError, "t_out must be finite and strictly increasing "
                                               "(at index %zd)", i);
            Py_DECREF(tseq);
            PyMem_Free(t_out);
            PyMem_Free(y_out);
            PyMem_Free(ctx);
            return NULL;
        }
    }
    Py_DECREF(tseq);
    ctx->params = params;
    ctx->x_star = x_star;
    ctx->x_lo = bounds[0];
    ctx->x_hi = bounds[1];
    ctx->p_lo = bounds[2];
    ctx->p_hi = bounds[3];
    bp_dopri5_stats stats = {0, 0, 0, 0.0};
    int status;
    Py_BEGIN_ALLOW_THREADS
    status = bp_dopri5(BP_CL_N, bp_cl_rhs, ctx, y, t_out, (long)n_out, y_out, rtol, atol,
                       max_steps, &stats);
    Py_END_ALLOW_THREADS
    PyObject *rows = PyList_New(status == 0 ? n_out : 0);
    if (rows != NULL && status == 0) {
        for (Py_ssize_t k = 0; k < n_out; k++) {
            PyObject *row = tuple_of_doubles(&y_out[k * BP_CL_N], BP_CL_N);
            if (row == NULL) {
                Py_CLEAR(rows);
                break;
            }
            PyList_SET_ITEM(rows, k, row);
        }
    }
    PyObject *y_reached = rows == NULL ? NULL : tuple_of_doubles(y, BP_CL_N);
    PyObject *result = NULL;
    if (y_reached == NULL)
        Py_XDECREF(rows);
    else
        result = Py_BuildValue("(iNlllidddN)", status, rows, stats.nfev, stats.naccept,
                               stats.nreject, ctx->bad_index, ctx->bad_value, ctx->bad_t,
                               stats.t, y_reached);
    PyMem_Free(t_out);
    PyMem_Free(y_out);
    PyMem_Free(ctx);
    return result;
}

/* ---- the plant alone, fixed-step RK4 (the rig emulator's physics) --------------------- */

typedef struct {
    const double *params;
    double U[BP_N_ACT], force[4];
    double x_lo, x_hi, p_lo, p_hi;
    int bad_index;
    double bad_value;
    casadi_int iw[BP_INT_SZ_IW];
    casadi_real w[BP_INT_SZ_W];
} bp_plant_ctx;

static int bp_plant_rhs(const double *y, double *dydt, bp_plant_ctx *c) {
    for (int i = 0; i < BP_PLANT_N; i++) {
        int ok = isfinite(y[i]);
        if (i == 0) ok = ok && y[i] > c->x_lo && y[i] < c->x_hi;
        if (i >= 2) ok = ok && y[i] >= c->p_lo && y[i] <= c->p_hi;
        if (!ok) {
            c->bad_index = i;
            c->bad_value = y[i];
            return 1;
        }
    }
    double xdot;
    if (bp_velocity(y, c->params, c->iw, c->w, &xdot) != 0 ||
        bp_eval_plant(y, xdot, c->U, c->force, c->params, c->iw, c->w, dydt) != 0)
        return 3;
    for (int i = 0; i < BP_PLANT_N; i++) {
        if (!isfinite(dydt[i])) {
            c->bad_index = -1;
            c->bad_value = dydt[i];
            return 2;
        }
    }
    return 0;
}

/* integrate_plant(params, y0, U, force, dt, n_steps, bounds)
 *   -> (status, (x, p, P1..PN), steps_done, bad_index, bad_value)
 * Eq. (7) with the N flows U held constant, n_steps classical RK4 steps of dt; y0 has N + 2
 * entries, bounds (x_lo, x_hi, P_lo, P_hi). */
static PyObject *mod_integrate_plant(PyObject *m, PyObject *args) {
    PyObject *o_params, *o_y0, *o_U, *o_force, *o_bounds;
    double dt;
    long n_steps;
    if (!PyArg_ParseTuple(args, "OOOOdlO", &o_params, &o_y0, &o_U, &o_force, &dt, &n_steps,
                          &o_bounds))
        return NULL;
    if (!(dt > 0) || !isfinite(dt) || n_steps < 0) {
        PyErr_Format(PyExc_ValueError, "dt must be > 0 and n_steps >= 0");
        return NULL;
    }
    bp_plant_ctx *c = PyMem_Calloc(1, sizeof(bp_plant_ctx));
    double params[BP_N_PARAMS], y[BP_PLANT_N], bounds[4];
    if (c == NULL) return PyErr_NoMemory();
    if (parse_doubles(o_params, params, BP_N_PARAMS, "params") < 0 ||
        parse_doubles(o_y0, y, BP_PLANT_N, "y0") < 0 ||
        parse_doubles(o_U, c->U, BP_N_ACT, "U (one flow per actuator)") < 0 ||
        parse_doubles(o_force, c->force, 4, "force") < 0 ||
        parse_doubles(o_bounds, bounds, 4, "bounds") < 0) {
        PyMem_Free(c);
        return NULL;
    }
    c->params = params;
    c->x_lo = bounds[0];
    c->x_hi = bounds[1];
    c->p_lo = bounds[2];
    c->p_hi = bounds[3];
    int status = 0;
    long done = 0;
    double k1[BP_PLANT_N], k2[BP_PLANT_N], k3[BP_PLANT_N], k4[BP_PLANT_N], yt[BP_PLANT_N];
    Py_BEGIN_ALLOW_THREADS
    for (; done < n_steps && status == 0; done++) {
        if ((status = bp_plant_rhs(y, k1, c)) != 0) break;
        for (int i = 0; i < BP_PLANT_N; i++) yt[i] = y[i] + 0.5 * dt * k1[i];
        if ((status = bp_plant_rhs(yt, k2, c)) != 0) break;
        for (int i = 0; i < BP_PLANT_N; i++) yt[i] = y[i] + 0.5 * dt * k2[i];
        if ((status = bp_plant_rhs(yt, k3, c)) != 0) break;
        for (int i = 0; i < BP_PLANT_N; i++) yt[i] = y[i] + dt * k3[i];
        if ((status = bp_plant_rhs(yt, k4, c)) != 0) break;
        for (int i = 0; i < BP_PLANT_N; i++)
            y[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    }
    Py_END_ALLOW_THREADS
    PyObject *y_end = tuple_of_doubles(y, BP_PLANT_N);
    PyObject *result = y_end == NULL ? NULL
                                     : Py_BuildValue("(iNlid)", status, y_end, done,
                                                     c->bad_index, c->bad_value);
    PyMem_Free(c);
    return result;
}

static PyMethodDef module_methods[] = {
    {"integrate_plant", mod_integrate_plant, METH_VARARGS,
     "integrate_plant(params, y0, U, force, dt, n_steps, bounds) -> (status, y, steps_done, "
     "bad_index, bad_value): eq. (7) with the N flows U constant, fixed-step RK4 in C; see "
     "bellowpair.firmware_host.emulator.physics"},
    {"function_names", mod_function_names, METH_NOARGS, "names of the compiled functions"},
    {"integrate_closed_loop", mod_integrate_closed_loop, METH_VARARGS,
     "integrate the shipped closed loop in C (Dormand-Prince 5(4)); see bellowpair.sim"},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef moduledef = {PyModuleDef_HEAD_INIT, BP_STR(BP_MODULE),
                                       "Compiled bellowpair functions of model " BP_MODEL_NAME
                                       " (from its generated C).", -1,
                                       module_methods, NULL, NULL, NULL, NULL};

/* No function's <c_symbol>_work() asks for more than its SZ_ macros (the arrays above are
 * sized by the macros); 0, or -1 with ImportError set. */
static int check_work_sizes(void) {
    for (size_t i = 0; i < sizeof(bp_table) / sizeof(bp_table[0]); i++) {
        const bp_entry *e = &bp_table[i];
        casadi_int sz_arg = 0, sz_res = 0, sz_iw = 0, sz_w = 0;
        if (e->work(&sz_arg, &sz_res, &sz_iw, &sz_w) != 0 || sz_arg > e->sz_arg ||
            sz_res > e->sz_res || sz_iw > e->sz_iw || sz_w > e->sz_w) {
            PyErr_Format(PyExc_ImportError,
                         "generated/ is inconsistent: %s_work() asks for (%lld, %lld, %lld, %lld) "
                         "but its SZ_ macros give (%lld, %lld, %lld, %lld)",
                         e->name, (long long)sz_arg, (long long)sz_res, (long long)sz_iw,
                         (long long)sz_w, (long long)e->sz_arg, (long long)e->sz_res,
                         (long long)e->sz_iw, (long long)e->sz_w);
            return -1;
        }
    }
    return 0;
}

PyMODINIT_FUNC BP_CAT(PyInit_, BP_MODULE)(void) {
    if (check_work_sizes() < 0) return NULL;
    if (PyType_Ready(&BPFunctionType) < 0) return NULL;
    PyObject *m = PyModule_Create(&moduledef);
    if (m == NULL) return NULL;
    Py_INCREF(&BPFunctionType);
    if (PyModule_AddObject(m, "Function", (PyObject *)&BPFunctionType) < 0 ||
        PyModule_AddStringConstant(m, "MODEL_HASH", BP_MODEL_HASH) < 0 ||
        PyModule_AddStringConstant(m, "CASADI_VERSION", BP_CASADI_VERSION) < 0 ||
        PyModule_AddIntConstant(m, "N_PARAMS", BP_N_PARAMS) < 0 ||
        PyModule_AddIntConstant(m, "N_ACTUATORS", BP_N_ACT) < 0 ||
        PyModule_AddStringConstant(m, "MODEL_NAME", BP_MODEL_NAME) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
