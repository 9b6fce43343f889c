"""Cached kernel launches: the per-call cost of Taichi's Python layer paid once."""

import taichi as ti


class Launcher:
    """Calls one Taichi kernel again and again with arguments of unchanging types.

    Taichi's ``kernel(*args)`` finds the compiled instance by inspecting every argument,
    then dispatches each through a chain of type checks into the launch context: ~0.35
    ms for a substep's ~40 arguments, as long as the whole substep of a 900-particle
    pile. Template arguments and argument types are fixed per Solver, so after the first
    call this keeps the compiled instance and which slot takes which kind of value, and
    writes the values straight into a new context (Taichi consumes one per launch). If
    Taichi's internals differ from 1.7's, it keeps to the plain call.
    """

    def __init__(self, kernel):
        self.kernel = kernel
        self._compiled = None
        self._plain = False

    def __call__(self, *args):
        if self._compiled is not None:
            return self._launch(args)
        result = self.kernel(*args)
        if not self._plain:
            try:
                self._prepare(args)
            except Exception:  # another Taichi: the plain call from now on
                self._compiled, self._plain = None, True
        return result

    def _prepare(self, args) -> None:
        from taichi.lang._ndarray import Ndarray
        from taichi.types import primitive_types

        primal = self.kernel._primal
        self._primal = primal
        compiled = primal.compiled_kernels[primal.ensure_compiled(*args)]
        runtime = ti.lang.impl.get_runtime()
        self._prog, self._sync = runtime.prog, runtime.sync
        arrays, floats, ints, templates = [], [], [], []
        slot = 0
        for pos, (meta, value) in enumerate(zip(primal.arguments, args)):
            needed = meta.annotation
            if isinstance(needed, ti.template):
                templates.append(pos)
                continue
            if id(needed) in primitive_types.real_type_ids:
                floats.append((slot, pos))
            elif id(needed) in (id(primitive_types.i32), id(primitive_types.i64)):
                ints.append((slot, pos))
            elif isinstance(value, Ndarray) and value.grad is None:
                arrays.append((slot, pos))
            else:
                raise TypeError("an argument the cached launch does not handle")
            slot += 1
        self._arrays, self._floats, self._ints = arrays, floats, ints
        self._templates = [(pos, args[pos]) for pos in templates]
        self._ret = primal.return_type
        self._data = self._prog.compile_kernel(
            self._prog.config(), self._prog.get_device_caps(), compiled
        )
        self._compiled = compiled

    def _launch(self, args):
        if ti.lang.impl.get_runtime().prog is not self._prog or any(
            args[pos] is not value and args[pos] != value for pos, value in self._templates
        ):  # a new Taichi runtime, or another compiled instance: start again
            self._compiled = None
            return self(*args)
        ctx = self._compiled.make_launch_context()  # one per launch: Taichi consumes it
        for slot, pos in self._arrays:
            ctx.set_arg_ndarray((slot,), args[pos].arr)
        for slot, pos in self._floats:
            ctx.set_arg_float((slot,), float(args[pos]))
        for slot, pos in self._ints:
            ctx.set_arg_int((slot,), int(args[pos]))
        self._prog.launch_kernel(self._data, ctx)
        if self._ret is None:
            return None
        self._sync()
        return self._primal.construct_kernel_ret(ctx, self._ret[0], (0,))
