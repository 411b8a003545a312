/* _bellowpair: a thin CPython wrapper over the CasADi-generated C in generated/.
 *
 * One type, Function: a generated function with its runtime parameter vector bound once and
 * an allowed range for each scalar input.  eval(*floats) checks every input (finite, inside
 * its range) before calling the generated code, checks every output is finite, and returns a
 * tuple of floats.  Work arrays are allocated once, at construction; a call allocates only
 * its result tuple.  The generated code itself never allocates.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#include "bellowpair_registry.h"

#define BP_MAX_PORTS 16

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
} bp_entry;

#define BP_ENTRY(name, sym, nin, nout, pidx) \
    {#name, sym, sym##_work, sym##_sparsity_in, sym##_sparsity_out, sym##_name_in, \
     sym##_name_out, nin, nout, pidx},
static const bp_entry bp_table[] = {BP_FUNCTION_TABLE(BP_ENTRY)};
#undef BP_ENTRY

typedef struct {
    PyObject_HEAD
    const bp_entry *entry;
    int n_scalar; /* inputs other than the parameter vector */
    double params[BP_N_PARAMS];
    double lo[BP_MAX_PORTS], hi[BP_MAX_PORTS];
    char lo_closed[BP_MAX_PORTS], hi_closed[BP_MAX_PORTS];
    PyObject *names;  /* tuple of str, one per scalar input */
    PyObject *units;  /* tuple of str */
    PyObject *envelope_error;   /* callable(name, value, lo, hi, unit, lo_closed, hi_closed) */
    PyObject *evaluation_error; /* exception class */
    const casadi_real **arg;
    casadi_real **res;
    casadi_int *iw;
    casadi_real *w;
    double in[BP_MAX_PORTS];
    double out[BP_MAX_PORTS];
} BPFunction;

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
    if (entry->n_in > BP_MAX_PORTS || entry->n_out > BP_MAX_PORTS) {
        PyErr_Format(PyExc_RuntimeError, "%s has too many ports for this wrapper", name);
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
        PyObject *bname, *bunit;
        int loc, hic;
        if (!PyArg_ParseTuple(PySequence_Fast_GET_ITEM(seq, i), "UUddpp", &bname, &bunit,
                              &self->lo[i], &self->hi[i], &loc, &hic))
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
    PyObject *result = PyTuple_New(self->entry->n_out);
    if (result == NULL) return NULL;
    for (int i = 0; i < self->entry->n_out; i++) {
        if (!isfinite(self->out[i])) {
            Py_DECREF(result);
            PyObject *value = PyFloat_FromDouble(self->out[i]);
            PyObject *inputs = PyTuple_New(self->n_scalar);
            if (value != NULL && inputs != NULL) {
                for (int k = 0; k < self->n_scalar; k++)
                    PyTuple_SET_ITEM(inputs, k, PyFloat_FromDouble(self->in[k]));
                PyErr_Format(self->evaluation_error,
                             "%s: output %s = %R is not finite for inputs %R = %R",
                             self->entry->name, self->entry->name_out(i), value, self->names,
                             inputs);
            }
            Py_XDECREF(value);
            Py_XDECREF(inputs);
            return NULL;
        }
        PyTuple_SET_ITEM(result, i, PyFloat_FromDouble(self->out[i]));
    }
    return result;
}

static PyObject *BPFunction_get_params(BPFunction *self, void *closure) {
    if (self->entry == NULL || self->entry->params_index < 0) Py_RETURN_NONE;
    PyObject *t = PyTuple_New(BP_N_PARAMS);
    if (t == NULL) return NULL;
    for (int i = 0; i < BP_N_PARAMS; i++) PyTuple_SET_ITEM(t, i, PyFloat_FromDouble(self->params[i]));
    return t;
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
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "bellowpair._bellowpair.Function",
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
    for (size_t i = 0; i < n; i++) PyTuple_SET_ITEM(t, (Py_ssize_t)i, PyUnicode_FromString(bp_table[i].name));
    return t;
}

static PyMethodDef module_methods[] = {
    {"function_names", mod_function_names, METH_NOARGS, "names of the compiled functions"},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef moduledef = {PyModuleDef_HEAD_INIT, "_bellowpair",
                                       "Compiled bellowpair functions (from generated/).", -1,
                                       module_methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__bellowpair(void) {
    if (PyType_Ready(&BPFunctionType) < 0) return NULL;
    PyObject *m = PyModule_Create(&moduledef);
    if (m == NULL) return NULL;
    Py_INCREF(&BPFunctionType);
    if (PyModule_AddObject(m, "Function", (PyObject *)&BPFunctionType) < 0 ||
        PyModule_AddStringConstant(m, "MODEL_HASH", BP_MODEL_HASH) < 0 ||
        PyModule_AddStringConstant(m, "CASADI_VERSION", BP_CASADI_VERSION) < 0 ||
        PyModule_AddIntConstant(m, "N_PARAMS", BP_N_PARAMS) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
