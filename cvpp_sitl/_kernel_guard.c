/* The type guard of the kernels built ahead of time (cvpp_sitl/_kernels.py, issue 14).

A function of a numba.pycc module converts its arguments to the types it was compiled for
without checking them (an int64 array passed for a float64 one is read as floats, another
number of dimensions or a strided view is read past or beside its data). numba's dispatcher
checks by typing every argument (~0.13 us per array). A Guard checks each argument against one
or more compiled signatures in a few nanoseconds, as numba's typeof would type it (the dtype, the
number of dimensions, the layout and writeable; float, int, bool scalars), calls the
first compiled function that matches, and calls `fallback` (numba's JIT of the same kernel)
when none does. So a call the build did not foresee is slower, never wrong.

    Guard(name, fallback, [(function, [spec, ...]), ...], py_func=None)
    spec: ("a", dtype, ndim, layout "C"/"F"/"A", writeable) | ("f",) | ("i",) | ("b",)
*/
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>
#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <numpy/arrayobject.h>
#include <numpy/arrayscalars.h>

typedef struct {
    char kind;               /* 'a' array, 'f' float64, 'i' int64, 'b' boolean */
    PyArray_Descr *descr;    /* arrays: the dtype */
    PyArray_Descr *seen;     /* ... and the last equivalent dtype object met (a record dtype is
                                its module's own object, compared field by field only once) */
    int ndim;
    char layout;             /* 'C', 'F' or 'A', as numba's typeof names it */
    int writeable;
} Spec;

typedef struct {
    PyObject *function;
    Py_ssize_t nargs;
    Spec *specs;
} Overload;

typedef struct {
    PyObject_HEAD
    vectorcallfunc vectorcall;
    PyObject *name;
    PyObject *fallback;
    PyObject *py_func;       /* the kernel's Python function, as numba's dispatcher gives it */
    Py_ssize_t n;
    Overload *overloads;
} Guard;

static int matches(Spec *s, PyObject *o) {
    switch (s->kind) {
    case 'f':
        return PyFloat_Check(o);  /* float and numpy.float64 */
    case 'i':
        if (PyLong_CheckExact(o)) {
            int overflow;
            PyLong_AsLongLongAndOverflow(o, &overflow);
            return overflow == 0;
        }
        return PyArray_IsScalar(o, Int64);
    case 'b':
        return PyBool_Check(o) || PyArray_IsScalar(o, Bool);
    case 'a': {
        if (!PyArray_Check(o)) return 0;
        PyArrayObject *a = (PyArrayObject *)o;
        if (PyArray_NDIM(a) != s->ndim) return 0;
        PyArray_Descr *d = PyArray_DESCR(a);
        if (d != s->descr && d != s->seen) {
            if (!PyArray_EquivTypes(d, s->descr)) return 0;
            Py_INCREF(d);
            Py_XSETREF(s->seen, d);
        }
        char layout = PyArray_IS_C_CONTIGUOUS(a) ? 'C' : (PyArray_IS_F_CONTIGUOUS(a) ? 'F' : 'A');
        if (layout != s->layout) return 0;
        return (PyArray_ISWRITEABLE(a) != 0) == s->writeable;
    }
    }
    return 0;
}

static PyObject *guard_call(PyObject *self, PyObject *const *args, size_t nargsf,
                            PyObject *kwnames) {
    Guard *g = (Guard *)self;
    Py_ssize_t nargs = PyVectorcall_NARGS(nargsf);
    if (kwnames == NULL) {
        for (Py_ssize_t k = 0; k < g->n; k++) {
            Overload *ov = &g->overloads[k];
            if (ov->nargs != nargs) continue;
            Py_ssize_t i = 0;
            while (i < nargs && matches(&ov->specs[i], args[i])) i++;
            if (i == nargs) return PyObject_Vectorcall(ov->function, args, nargs, NULL);
        }
    }
    return PyObject_Vectorcall(g->fallback, args, nargsf, kwnames);
}

static void guard_dealloc(Guard *g) {
    for (Py_ssize_t k = 0; k < g->n; k++) {
        Overload *ov = &g->overloads[k];
        for (Py_ssize_t i = 0; i < ov->nargs; i++) {
            Py_XDECREF(ov->specs[i].descr);
            Py_XDECREF(ov->specs[i].seen);
        }
        PyMem_Free(ov->specs);
        Py_XDECREF(ov->function);
    }
    PyMem_Free(g->overloads);
    Py_XDECREF(g->name);
    Py_XDECREF(g->fallback);
    Py_XDECREF(g->py_func);
    Py_TYPE(g)->tp_free((PyObject *)g);
}

static int parse_spec(PyObject *t, Spec *s) {
    const char *kind;
    PyObject *dtype = NULL;
    const char *layout = "A";
    int ndim = 0, writeable = 1;
    if (!PyTuple_Check(t) || PyTuple_GET_SIZE(t) < 1) {
        PyErr_SetString(PyExc_TypeError, "a spec is a tuple");
        return -1;
    }
    if (!PyArg_ParseTuple(t, "s|Oisp", &kind, &dtype, &ndim, &layout, &writeable))
        return -1;
    s->kind = kind[0];
    s->descr = NULL;
    s->seen = NULL;
    if (s->kind == 'a') {
        if (dtype == NULL || !PyArray_DescrConverter(dtype, &s->descr)) {
            PyErr_SetString(PyExc_TypeError, "an array spec needs a dtype");
            return -1;
        }
        s->ndim = ndim;
        s->layout = layout[0];
        s->writeable = writeable;
    } else if (s->kind != 'f' && s->kind != 'i' && s->kind != 'b') {
        PyErr_Format(PyExc_ValueError, "unknown spec kind %s", kind);
        return -1;
    }
    return 0;
}

static PyObject *guard_new(PyTypeObject *type, PyObject *args, PyObject *kwds) {
    static char *kwlist[] = {"name", "fallback", "overloads", "py_func", NULL};
    PyObject *name, *fallback, *overloads, *py_func = Py_None;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "UOO!|O", kwlist, &name, &fallback,
                                     &PyList_Type, &overloads, &py_func))
        return NULL;
    Guard *g = (Guard *)type->tp_alloc(type, 0);
    if (g == NULL) return NULL;
    g->vectorcall = guard_call;
    Py_INCREF(name);
    g->name = name;
    Py_INCREF(fallback);
    g->fallback = fallback;
    Py_INCREF(py_func);
    g->py_func = py_func;
    Py_ssize_t n = PyList_GET_SIZE(overloads);
    g->overloads = PyMem_Calloc(n ? n : 1, sizeof(Overload));
    if (g->overloads == NULL) goto fail;
    for (Py_ssize_t k = 0; k < n; k++) {
        PyObject *function, *specs;
        if (!PyArg_ParseTuple(PyList_GET_ITEM(overloads, k), "OO!", &function, &PyList_Type,
                              &specs))
            goto fail;
        Overload *ov = &g->overloads[k];
        g->n = k + 1;
        Py_INCREF(function);
        ov->function = function;
        ov->specs = PyMem_Calloc(PyList_GET_SIZE(specs) + 1, sizeof(Spec));
        if (ov->specs == NULL) goto fail;
        for (Py_ssize_t i = 0; i < PyList_GET_SIZE(specs); i++) {
            ov->nargs = i;
            if (parse_spec(PyList_GET_ITEM(specs, i), &ov->specs[i]) < 0) goto fail;
        }
        ov->nargs = PyList_GET_SIZE(specs);
    }
    return (PyObject *)g;
fail:
    Py_DECREF(g);
    return NULL;
}

static PyObject *guard_call_tuple(PyObject *self, PyObject *args, PyObject *kwargs) {
    return PyVectorcall_Call(self, args, kwargs);
}

static PyObject *guard_repr(Guard *g) {
    return PyUnicode_FromFormat("<kernel %U: %zd compiled signature(s), else numba's JIT>",
                                g->name, g->n);
}

static PyMemberDef guard_members[] = {
    {"__name__", T_OBJECT, offsetof(Guard, name), READONLY, "the kernel's name"},
    {"fallback", T_OBJECT, offsetof(Guard, fallback), READONLY, "called when no signature fits"},
    {"py_func", T_OBJECT, offsetof(Guard, py_func), READONLY, "the kernel's Python function"},
    {NULL},
};

static PyObject *guard_compiled(Guard *g, void *closure) {
    return PyLong_FromSsize_t(g->n);
}

static PyGetSetDef guard_getset[] = {
    {"compiled", (getter)guard_compiled, NULL, "number of compiled signatures", NULL},
    {NULL},
};

static PyTypeObject GuardType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "cvpp_sitl_kernel_guard.Guard",
    .tp_basicsize = sizeof(Guard),
    .tp_dealloc = (destructor)guard_dealloc,
    .tp_vectorcall_offset = offsetof(Guard, vectorcall),
    .tp_call = guard_call_tuple,
    .tp_repr = (reprfunc)guard_repr,
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_VECTORCALL,
    .tp_doc = "A kernel built ahead of time, its arguments checked; else numba's JIT.",
    .tp_new = guard_new,
    .tp_members = guard_members,
    .tp_getset = guard_getset,
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "cvpp_sitl_kernel_guard", NULL, -1, NULL,
};

PyMODINIT_FUNC PyInit_cvpp_sitl_kernel_guard(void) {
    import_array();
    if (PyType_Ready(&GuardType) < 0) return NULL;
    PyObject *m = PyModule_Create(&module);
    if (m == NULL) return NULL;
    Py_INCREF(&GuardType);
    if (PyModule_AddObject(m, "Guard", (PyObject *)&GuardType) < 0) {
        Py_DECREF(&GuardType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
