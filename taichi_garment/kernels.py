"""Small Taichi kernels of the cloth solver. All arrays are ``ti.ndarray`` arguments.

Determinism: every particle update is a gather (a particle reads its neighbours and
writes only itself) or a per-colour spring projection (no two springs of a colour share a
particle), so no float ``atomic_add`` decides a result and CPU replays are bit-identical.
"""


import taichi as ti

from taichi_garment import colliders as _colliders

vec3 = ti.math.vec3
NEIGHBOR_CAPACITY = 32

Vec3Arr = ti.types.ndarray(dtype=vec3, ndim=1)
Vec2Arr = ti.types.ndarray(dtype=ti.math.vec2, ndim=1)
IVec2Arr = ti.types.ndarray(dtype=ti.math.ivec2, ndim=1)
FArr = ti.types.ndarray(dtype=ti.f32, ndim=1)
IArr = ti.types.ndarray(dtype=ti.i32, ndim=1)
IArr2 = ti.types.ndarray(dtype=ti.i32, ndim=2)
Vec3Arr2 = ti.types.ndarray(dtype=vec3, ndim=2)


@ti.func
def _predict(
    i, x: ti.template(), v: ti.template(), x_prev: ti.template(), w: ti.template(),
    inv_mass: ti.template(), enabled: ti.template(), attach: ti.template(),
    attach_offset: ti.template(), handles: ti.template(), alpha, gravity, h,
):
    """Explicit prediction x* = x + h v + h^2 g; a grasped particle follows its gripper
    (handle interpolated by ``alpha`` in [0,1] across the frame) with infinite mass."""
    x_prev[i] = x[i]
    if enabled[i] == 0:
        w[i] = 0.0
        v[i] = vec3(0.0)
    elif attach[i] >= 0:
        k = attach[i]
        x[i] = handles[0, k] * (1.0 - alpha) + handles[1, k] * alpha + attach_offset[i]
        w[i] = 0.0
    else:
        v[i] = v[i] + gravity * h
        x[i] = x[i] + v[i] * h
        w[i] = inv_mass[i]


@ti.func
def _project_spring(
    s, x: ti.template(), x_prev: ti.template(), w: ti.template(), pairs: ti.template(),
    params: ti.template(), lam: ti.template(), inv_h2, h, damp: ti.template(),
):
    i = pairs[s][0]
    j = pairs[s][1]
    wi = w[i]
    wj = w[j]
    if wi + wj > 0.0:
        d = x[i] - x[j]
        length = d.norm()
        if length > 1e-9:
            n = d / length
            alpha_t = params[s][1] * inv_h2
            c = length - params[s][0]
            dlam = (-c - alpha_t * lam[s]) / (wi + wj + alpha_t)
            lam[s] = lam[s] + dlam
            corr = dlam
            if ti.static(damp):
                # Damping in position form: remove the fraction dh/(1+dh) (implicit decay
                # at rate d = params[2] 1/s) of this substep's relative motion along the spring.
                rel = ((x[i] - x_prev[i]) - (x[j] - x_prev[j])).dot(n)
                dh = params[s][2] * h
                corr -= dh / (1.0 + dh) * rel / (wi + wj)
            x[i] = x[i] + wi * corr * n
            x[j] = x[j] - wj * corr * n


@ti.func
def _gather_contact(
    i, x: ti.template(), x_prev: ti.template(), w: ti.template(), radius: ti.template(),
    friction: ti.template(), nbr: ti.template(), nbr_count: ti.template(),
):
    """Sum of contact corrections on particle i from its neighbour list (Jacobi)."""
    dx = vec3(0.0)
    count = 0
    wi = w[i]
    if wi > 0.0:
        # Hoisted loads: ndarrays may alias, so the compiler would reload them per neighbour.
        xi = x[i]
        step_i = xi - x_prev[i]
        ri = radius[i]
        fi = friction[i]
        for k in range(nbr_count[i]):
            j = nbr[i, k]
            d = xi - x[j]
            dist2 = d.dot(d)
            rest = ri + radius[j]
            if dist2 < rest * rest and dist2 > 1e-18:
                dist = ti.sqrt(dist2)
                share = wi / (wi + w[j])
                n = d / dist
                pen = rest - dist
                rel = step_i - (x[j] - x_prev[j])
                rel_t = rel - rel.dot(n) * n
                slip = rel_t.norm()
                fj = friction[j]
                mu_s = ti.sqrt(fi[0] * fj[0])
                scale = 1.0
                if slip >= mu_s * pen:
                    scale = ti.min(1.0, ti.sqrt(fi[1] * fj[1]) * pen / slip)
                dx += share * (pen * n - scale * rel_t)
                count += 1
    return dx, count


@ti.kernel
def measure_particles(
    x: Vec3Arr, v: Vec3Arr, garment: IArr, enabled: IArr, out: ti.types.ndarray(ndim=2)
):
    """Per garment: out[g,0] = max speed (m/s), out[g,1] = count of non-finite values."""
    for g in range(out.shape[0]):
        out[g, 0] = 0.0
        out[g, 1] = 0.0
    for i in x:
        if enabled[i] != 0:
            g = garment[i]
            s = v[i].norm()
            bad = 0
            for k in ti.static(range(3)):
                if not (ti.abs(x[i][k]) < 1e30 and ti.abs(v[i][k]) < 1e30):
                    bad = 1
            if bad != 0:
                ti.atomic_add(out[g, 1], 1.0)
            else:
                ti.atomic_max(out[g, 0], s)


@ti.func
def _cell_of(p, inv_cell):
    return ti.cast(ti.floor(p * inv_cell), ti.i32)


@ti.func
def _hash(c, mask):
    return ((c[0] * 73856093) ^ (c[1] * 19349663) ^ (c[2] * 83492791)) & mask


@ti.func
def _excluded(i, j, excl_offsets: ti.template(), excl_indices: ti.template()):
    """Binary search for j in the sorted spring-neighbour row of i."""
    lo = excl_offsets[i]
    hi = excl_offsets[i + 1]
    found = False
    while lo < hi:
        mid = (lo + hi) // 2
        val = excl_indices[mid]
        if val == j:
            found = True
            lo = hi
        elif val < j:
            lo = mid + 1
        else:
            hi = mid
    return found


@ti.kernel
def build_neighbors(
    x: Vec3Arr,
    rest: Vec3Arr,
    radius: FArr,
    garment: IArr,
    enabled: IArr,
    excl_offsets: IArr,
    excl_indices: IArr,
    bucket_of: IArr,
    bucket_start: IArr,
    bucket_cursor: IArr,
    bucket_items: IArr,
    bucket_points: ti.types.ndarray(dtype=ti.math.vec4, ndim=1),
    nbr: IArr2,
    nbr_count: IArr,
    overflow: IArr,
    inv_cell: ti.f32,
    margin: ti.f32,
):
    """Spatial-hash neighbour lists: for each particle, the (up to NEIGHBOR_CAPACITY)
    lowest-index particles within contact distance + ``margin`` that may collide with it.

    Lists are kept sorted by index, which makes them independent of the (thread-order)
    order in which buckets were filled, hence deterministic.
    """
    mask = bucket_cursor.shape[0] - 1
    for b in bucket_cursor:
        bucket_cursor[b] = 0
    overflow[0] = 0
    for i in x:
        b = _hash(_cell_of(x[i], inv_cell), mask)
        bucket_of[i] = b
        ti.atomic_add(bucket_cursor[b], 1)
    bucket_start[0] = 0
    ti.loop_config(serialize=True)
    for b in range(mask + 1):
        bucket_start[b + 1] = bucket_start[b] + bucket_cursor[b]
    for b in bucket_cursor:
        bucket_cursor[b] = bucket_start[b]
    for i in x:
        slot = ti.atomic_add(bucket_cursor[bucket_of[i]], 1)
        bucket_items[slot] = i
        # A bucket-ordered copy of (position, radius): candidate scans read contiguous memory.
        bucket_points[slot] = ti.math.vec4(x[i][0], x[i][1], x[i][2], radius[i])
    for i in x:
        count = 0
        if enabled[i] != 0:
            xi = x[i]
            ri = radius[i]
            gi = garment[i]
            ci = _cell_of(xi, inv_cell)
            for dz, dy, dx in ti.ndrange((-1, 2), (-1, 2), (-1, 2)):
                b = _hash(ci + ti.Vector([dx, dy, dz]), mask)
                for slot in range(bucket_start[b], bucket_start[b + 1]):
                    q = bucket_points[slot]
                    reach = ri + q[3]
                    d = xi - ti.Vector([q[0], q[1], q[2]])
                    if d.dot(d) >= (reach + margin) ** 2:
                        continue
                    j = bucket_items[slot]
                    if j == i or enabled[j] == 0:
                        continue
                    if gi == garment[j]:
                        if (rest[i] - rest[j]).norm() < reach:
                            continue
                        if _excluded(i, j, excl_offsets, excl_indices):
                            continue
                    # Sorted insert; when full keep the lowest indices (order-independent).
                    # Two cells may hash to one bucket, so a candidate can come twice.
                    k = count
                    while k > 0 and nbr[i, k - 1] > j:
                        k -= 1
                    if k > 0 and nbr[i, k - 1] == j:
                        continue
                    if count == NEIGHBOR_CAPACITY:
                        ti.atomic_add(overflow[0], 1)
                        if k == count:
                            continue
                        count -= 1
                    m = count
                    while m > k:
                        nbr[i, m] = nbr[i, m - 1]
                        m -= 1
                    nbr[i, k] = j
                    count += 1
        nbr_count[i] = count


SPREAD_BLOCK = 256


@ti.kernel
def displacement_spread(x: Vec3Arr, x_build: Vec3Arr, enabled: IArr, blocks: Vec3Arr2) -> ti.f32:
    """Diagonal (m) of the bounding box of displacements since the last neighbour build.

    Any two particles have approached each other by at most this much, so neighbour
    lists built with a margin larger than it are still complete. Min/max per block of
    particles, then over blocks: no float atomics, so the decision is deterministic.
    """
    n = x.shape[0]
    for b in range(blocks.shape[1]):
        lo = vec3(1e30)
        hi = vec3(-1e30)
        for i in range(b * SPREAD_BLOCK, ti.min(n, (b + 1) * SPREAD_BLOCK)):
            if enabled[i] != 0:
                d = x[i] - x_build[i]
                lo = ti.min(lo, d)
                hi = ti.max(hi, d)
        blocks[0, b] = lo
        blocks[1, b] = hi
    lo = vec3(1e30)
    hi = vec3(-1e30)
    ti.loop_config(serialize=True)
    for b in range(blocks.shape[1]):
        lo = ti.min(lo, blocks[0, b])
        hi = ti.max(hi, blocks[1, b])
    spread = 0.0
    if lo[0] <= hi[0]:
        spread = (hi - lo).norm()
    return spread


@ti.func
def _collide(
    i, x: ti.template(), x_prev: ti.template(), w: ti.template(), thickness: ti.template(),
    friction: ti.template(), ops: ti.template(), prim_i: ti.template(), prim_f: ti.template(),
    grid: ti.template(), coll_i: ti.template(), coll_f: ti.template(), num_colliders,
):
    """Keep particle i ``thickness`` m outside every SDF collider, with Coulomb friction:
    this substep's tangential slip is cancelled while below mu_s times the penetration
    (static), else reduced by mu_k times it (kinetic)."""
    if w[i] > 0.0:
        for c in range(num_colliders):
            if _colliders.aabb_distance(c, x[i], coll_f) <= thickness[i]:
                sd = _colliders.eval_collider(c, x[i], ops, prim_i, prim_f, grid, coll_i)
                pen = thickness[i] - sd[0]
                if pen > 0.0:
                    n = ti.Vector([sd[1], sd[2], sd[3]])
                    xi = x[i] + pen * n
                    rel = xi - x_prev[i]
                    rel_t = rel - rel.dot(n) * n
                    slip = rel_t.norm()
                    mu_s = ti.sqrt(coll_f[c, 0] * friction[i][0])
                    scale = 1.0
                    if slip >= mu_s * pen:
                        scale = ti.min(1.0, ti.sqrt(coll_f[c, 1] * friction[i][1]) * pen / slip)
                    x[i] = xi - scale * rel_t


@ti.kernel
def substep(
    num_colors: ti.template(),
    iterations: ti.template(),
    with_contact: ti.template(),
    x: Vec3Arr,
    v: Vec3Arr,
    x_prev: Vec3Arr,
    w: FArr,
    dx: Vec3Arr,
    lam: FArr,
    inv_mass: FArr,
    enabled: IArr,
    attach: IArr,
    attach_offset: Vec3Arr,
    handles: Vec3Arr2,
    pairs: IVec2Arr,
    params: Vec3Arr,
    color_offsets: IArr,
    radius: FArr,
    friction: Vec2Arr,
    nbr: IArr2,
    nbr_count: IArr,
    thickness: FArr,
    ops: ti.types.ndarray(),
    prim_i: ti.types.ndarray(),
    prim_f: ti.types.ndarray(),
    grid: ti.types.ndarray(),
    coll_i: ti.types.ndarray(),
    coll_f: ti.types.ndarray(),
    num_colliders: ti.i32,
    alpha: ti.f32,
    gravity: vec3,
    h: ti.f32,
    relaxation: ti.f32,
):
    """One XPBD substep of h seconds, fused into one launch:

    1. predict positions under gravity (grasped particles follow their gripper);
    2. ``iterations`` times: project springs colour by colour (Gauss-Seidel across
       colours, parallel within one; damping in the first pass), then cloth-cloth
       contact as an averaged Jacobi pass over the neighbour lists;
    3. push particles out of the colliders with friction; v = (x - x_prev) / h.
    """
    for i in x:
        _predict(i, x, v, x_prev, w, inv_mass, enabled, attach, attach_offset, handles,
                 alpha, gravity, h)
    for s in lam:
        lam[s] = 0.0
    inv_h2 = 1.0 / (h * h)
    for it in ti.static(range(iterations)):
        for c in ti.static(range(num_colors)):
            for s in range(color_offsets[c], color_offsets[c + 1]):
                _project_spring(s, x, x_prev, w, pairs, params, lam, inv_h2, h, it == 0)
        if ti.static(with_contact):
            for i in x:
                corr, count = _gather_contact(i, x, x_prev, w, radius, friction, nbr, nbr_count)
                dx[i] = corr * (relaxation / ti.max(count, 1))
            for i in x:
                x[i] = x[i] + dx[i]
    for i in x:
        _collide(i, x, x_prev, w, thickness, friction, ops, prim_i, prim_f, grid, coll_i,
                 coll_f, num_colliders)
        v[i] = (x[i] - x_prev[i]) / h
