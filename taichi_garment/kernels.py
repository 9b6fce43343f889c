"""Small Taichi kernels of the cloth solver. All arrays are ``ti.ndarray`` arguments.

Determinism: every particle update is a gather (a particle reads its neighbours and
writes only itself), a per-colour spring projection (no two springs of a colour share a
particle) or a serial pass over the springs of one block of particles (no two blocks
share a particle), so no float ``atomic_add`` decides a result and CPU replays are
bit-identical.
"""


import taichi as ti

from taichi_garment import colliders as _colliders

vec3 = ti.math.vec3
# The neighbour-list validity check works on blocks of particles: block b holds the
# particles spread[spread_starts[b]:spread_starts[b + 1]] (compact patches of one garment,
# see solver.spread_blocks); boxes[DISP_LO, b]..boxes[DISP_HI, b] bound their displacements
# (m) since the last neighbour build a free substep ahead, boxes[SEEN_LO, b]..boxes[SEEN_HI,
# b] those of the positions this substep's contact passes read, boxes[BUILD_LO,
# b]..boxes[BUILD_HI, b] their positions (m) at the build.
DISP_LO, DISP_HI, BUILD_LO, BUILD_HI, SEEN_LO, SEEN_HI = range(6)
#: What the substep kernels return when their own contact passes may have missed a pair
#: (the lists were not valid for the positions they read): the solver undoes the
#: substep, builds and runs it again.
LISTS_MISSED = 1e30
#: Runs of one substep at most (see LISTS_MISSED): a second on lists built at its start,
#: then runs on lists of a wider margin (see :func:`_redo_margin`); one still missing a
#: pair after that is kept (``ContactStats.missed``, warned about).
MAX_SUBSTEP_RUNS = 4
#: m: the lists hold every pair within its contact distance + margin + LIST_SLACK, and
#: the validity checks let pairs close in by the margin only, so that float32 rounding
#: (~1e-7 m) of positions, displacement boxes or cell bounds never decides whether a pair
#: that comes into contact is listed.
LIST_SLACK = 1e-5
#: The hash cell's size over the reach of a query (2 max radius + margin + LIST_SLACK):
#: a little more, so rounding never adds a row of cells to the scan.
CELL_SLACK = 1.0 + 1e-4

# Loops over those blocks run as this many tasks of consecutive blocks (see CHUNK): a few
# per CPU thread balance the load.
SPREAD_TASKS = 16
# Taichi 1.7's CPU backend hands its threads range-for iterations in chunks of at least
# 512 whatever ``block_dim`` says (its adaptive block size; the compile option to turn it
# off is not honoured), so a loop over a few heavy items (blocks of particles or springs)
# runs on one thread. Loops over such items stride by CHUNK: item k is iteration
# k * CHUNK, alone in its chunk, and each chunk can go to another thread.
CHUNK = 512


@ti.func
def _cell(contact, margin):
    """The hash cell (m) for lists of ``margin`` m: ``contact`` m is twice the largest
    contact radius (see :func:`build_neighbors`)."""
    return (contact + margin + LIST_SLACK) * CELL_SLACK


# Static per-particle properties, one vector each (fewer kernel arguments, ~7 us each per
# launch): inverse mass 1/kg, contact radius m, collider thickness m, square roots of the
# static and kinetic friction coefficients (a pair's coefficient is their product).
PROP_INV_MASS, PROP_RADIUS, PROP_THICKNESS, PROP_MU_S, PROP_MU_K = range(5)
Props = ti.types.vector(5, ti.f32)
PropsArr = ti.types.ndarray(dtype=Props, ndim=1)

Vec3Arr = ti.types.ndarray(dtype=vec3, ndim=1)
Vec4Arr = ti.types.ndarray(dtype=ti.math.vec4, ndim=1)
Vec2Arr = ti.types.ndarray(dtype=ti.math.vec2, ndim=1)
IVec2Arr = ti.types.ndarray(dtype=ti.math.ivec2, ndim=1)
FArr = ti.types.ndarray(dtype=ti.f32, ndim=1)
IArr = ti.types.ndarray(dtype=ti.i32, ndim=1)
IArr2 = ti.types.ndarray(dtype=ti.i32, ndim=2)
Vec3Arr2 = ti.types.ndarray(dtype=vec3, ndim=2)
Vec4Arr2 = ti.types.ndarray(dtype=ti.math.vec4, ndim=2)


@ti.func
def _handle_point(a, attach: ti.template(), attach_offset: ti.template(),
                  handles: ti.template(), alpha):
    """Where grasped particle a is held (m) at the fraction ``alpha`` of the frame.
    ``handles`` (2, grippers) vec4: each gripper's position (m) and grip (see
    :func:`_grip`) at the frame's start and end."""
    k = attach[a]
    p = handles[0, k] * (1.0 - alpha) + handles[1, k] * alpha
    return vec3(p[0], p[1], p[2]) + attach_offset[a]


@ti.func
def _grip(a, attach: ti.template(), handles: ti.template(), alpha):
    """The stiffness (N/m) tying grasped particle a to its handle point at the fraction
    ``alpha`` of the frame; negative: a rigid grasp (infinite mass, the handle's
    velocity, see :meth:`Gripper.grip`)."""
    k = attach[a]
    return handles[0, k][3] * (1.0 - alpha) + handles[1, k][3] * alpha


@ti.func
def _pull_to_handle(
    i, x: ti.template(), w: ti.template(), attach: ti.template(),
    attach_offset: ti.template(), handles: ti.template(), alpha, inv_h2,
):
    """A compliant grasp: grasped particle i, a free particle, is pulled towards its
    handle point by a zero-length XPBD spring of stiffness :func:`_grip` (compliance
    1/stiffness, ``inv_h2`` 1/s^2).

    Why not rigid: a rigid grasp pushes whatever is in its way with unbounded force, and
    a carry crushed cloth against the pile (edges at 5-50 % of their rest length, tens
    of joules held in one garment's springs); let go, that strain resolved within a few
    substeps and threw garments metres up (a quarter of random sofa pick-and-places)."""
    if attach[i] >= 0 and w[i] > 0.0:
        stiffness = _grip(i, attach, handles, alpha)
        if stiffness > 0.0:
            pull = w[i] * stiffness / (w[i] * stiffness + inv_h2)
            target = _handle_point(i, attach, attach_offset, handles, alpha)
            x[i] = x[i] + (target - x[i]) * pull


@ti.func
def _predict(
    i, x: ti.template(), v: ti.template(), x_prev: ti.template(), x_pred: ti.template(),
    w: ti.template(), props: ti.template(), enabled: ti.template(), attach: ti.template(),
    attach_offset: ti.template(), handles: ti.template(), alpha, inv_h, gravity, h,
):
    """Explicit prediction x* = x + h v + h^2 g, kept in ``x_pred`` (m); a grasped
    particle follows its gripper (handle interpolated by ``alpha`` in [0,1] across the
    frame) with infinite mass and the handle's velocity; under a compliant grasp
    (:func:`_grip` >= 0) it is predicted as a free particle, and
    :func:`_pull_to_handle` pulls it to its handle point."""
    x_prev[i] = x[i]
    if enabled[i] == 0:
        w[i] = 0.0
        v[i] = vec3(0.0)
    elif attach[i] >= 0 and _grip(i, attach, handles, alpha) < 0.0:
        x[i] = _handle_point(i, attach, attach_offset, handles, alpha)
        v[i] = (x[i] - x_prev[i]) * inv_h
        w[i] = 0.0
    else:
        v[i] = v[i] + gravity * h
        x[i] = x[i] + v[i] * h
        w[i] = props[i][PROP_INV_MASS]
    x_pred[i] = x[i]


@ti.func
def _tether(
    i, x: ti.template(), w: ti.template(), tether: ti.template(), tether_length: ti.template(),
    attach: ti.template(), attach_offset: ti.template(), handles: ti.template(), alpha,
):
    """Long-range attachment (Kim, Chentanez and Mueller 2012): free particle i stays
    within its rest geodesic distance (m) of its nearest grasped particle. The anchor's
    position comes from its handle, not from x (another thread may be moving it)."""
    a = tether[i]
    if a >= 0 and w[i] > 0.0:
        xa = _handle_point(a, attach, attach_offset, handles, alpha)
        d = x[i] - xa
        dist = d.norm()
        limit = tether_length[i]
        if dist > limit:
            x[i] = xa + d * (limit / dist)


@ti.func
def _project_spring(
    s, x: ti.template(), x_prev: ti.template(), w: ti.template(), pairs: ti.template(),
    params: ti.template(), lam: ti.template(), inv_h2, h, first: ti.template(),
):
    """XPBD projection of spring s (params[s] = rest length m, compliance m/N, damping 1/s).

    ``first``: the substep's first pass, which starts the multiplier from zero (so no
    separate reset pass is needed) and damps the spring. ``inv_h2`` (1/s^2) is built from
    the host's 1/h: derived from h in the kernel, fast math would turn its products into
    divisions.
    """
    i = pairs[s][0]
    j = pairs[s][1]
    wi = w[i]
    wj = w[j]
    lam_s = 0.0
    if ti.static(not first):
        lam_s = lam[s]
    dlam = 0.0
    if wi + wj > 0.0:
        xi = x[i]
        xj = x[j]
        d = xi - xj
        length = d.norm()
        if length > 1e-9:
            n = d * (1.0 / length)
            alpha_t = params[s][1] * inv_h2
            dlam = (params[s][0] - length - alpha_t * lam_s) / (wi + wj + alpha_t)
            corr = dlam
            if ti.static(first):
                # Damping in position form: remove the fraction dh/(1+dh) (implicit decay
                # at rate d = params[2] 1/s) of this substep's relative motion along the spring.
                rel = (d - (x_prev[i] - x_prev[j])).dot(n)
                dh = params[s][2] * h
                corr -= dh * rel / ((1.0 + dh) * (wi + wj))
            x[i] = xi + wi * corr * n
            x[j] = xj - wj * corr * n
    lam[s] = lam_s + dlam


@ti.func
def _gather_contact(
    i, x: ti.template(), x_prev: ti.template(), w: ti.template(), props: ti.template(),
    nbr: ti.template(), nbr_count: ti.template(), hits: ti.template(),
    contacts: ti.template(), read,
):
    """Sum of contact corrections (m) on particle i from its neighbour list (Jacobi), and
    the number of contacts; a pair's contact distance is :func:`_pair_distance`, its
    friction coefficients the geometric means.

    Each pair's correction is divided by the larger of its two particles' contact counts
    in the previous pass (``contacts[read]`` (2, N), see :func:`_contact_pass`), so i and
    j move by equal and opposite momenta. Dividing each particle's sum by its own count
    (the usual averaged Jacobi) breaks that: a particle with one contact pushed one with
    ten ten times harder than it was pushed back, and garments gained momentum from
    nothing (a scarf alone on a plane kept 12 m/s RMS, a settled pile boiled)."""
    dx = vec3(0.0)
    count = 0
    wi = w[i]
    if wi > 0.0:
        # Hoisted loads: ndarrays may alias, so the compiler would reload them per neighbour.
        xi = x[i]
        pi = props[i]
        ri = pi[PROP_RADIUS]
        # Two loops: the partners in reach first, into row i of ``hits`` (N, K), then the
        # contact of each. In one loop LLVM computed the whole contact (square roots,
        # divisions, five more loads) for every listed partner and kept it only where in
        # reach: ~1 % of a settled pile's listed pairs are, and the pass took 3x as long.
        found = 0
        for k in range(nbr_count[i]):
            j = nbr[i, k]
            d = xi - x[j]
            rest = _pair_distance(ri, props[j][PROP_RADIUS])
            if d.dot(d) < rest * rest:
                hits[i, found] = j
                found += 1
        step_i = xi - x_prev[i]
        for k in range(found):
            j = hits[i, k]
            d = xi - x[j]
            dist2 = d.dot(d)
            if dist2 > 1e-18:
                rest = _pair_distance(ri, props[j][PROP_RADIUS])
                dist = ti.sqrt(dist2)
                n = d * (1.0 / dist)
                pen = rest - dist
                rel = step_i - (x[j] - x_prev[j])
                rel_t = rel - rel.dot(n) * n
                slip2 = rel_t.dot(rel_t)
                pj = props[j]
                scale = 1.0
                # Static while the slip is below mu_s times the penetration, else reduced
                # by mu_k times it.
                limit = pi[PROP_MU_S] * pj[PROP_MU_S] * pen
                if slip2 > limit * limit:
                    mu_k = pi[PROP_MU_K] * pj[PROP_MU_K]
                    scale = ti.min(1.0, mu_k * pen / ti.sqrt(slip2))
                share = wi / ((wi + w[j]) * ti.max(contacts[read, i], contacts[read, j], 1))
                dx += share * (pen * n - scale * rel_t)
                count += 1
    return dx, count


@ti.kernel
def measure_particles(
    x: Vec3Arr, v: Vec3Arr, garment: IArr, enabled: IArr, out: ti.types.ndarray(ndim=2)
):
    """Per garment: out[g,0] = max speed (m/s), out[g,1] = count of non-finite values."""
    # Serial: a parallel pass over a few garments costs more (a thread wake-up) than it does.
    ti.loop_config(serialize=True)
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


# Buckets of the spatial hash: each run of ROW_BUCKETS cells along x (aligned) hashes to a
# group of as many consecutive buckets, filled in x order, so the cells of a row that a
# query sphere crosses are at most two contiguous runs of sorted particles.
ROW_BUCKETS = 16


@ti.func
def _cell_of(p, inv_cell):
    return ti.cast(ti.floor(p * inv_cell), ti.i32)


@ti.func
def _bucket(c, mask):
    """Bucket of cell c (ivec3): hash of its run of cells in the high bits, x in the low."""
    run = ((c[0] // ROW_BUCKETS) * 73856093) ^ (c[1] * 19349663) ^ (c[2] * 83492791)
    return (run * ROW_BUCKETS + (c[0] & (ROW_BUCKETS - 1))) & mask


@ti.func
def _gap_to_cell(p, c, cell):
    """Distance (m) along one axis from coordinate p to the cell [c, c+1) * cell."""
    lo = c * cell
    return ti.max(0.0, ti.max(lo - p, p - (lo + cell)))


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


@ti.func
def _may_collide(
    i, j, gi, gj, reach, rest: ti.template(), excl_offsets: ti.template(),
    excl_indices: ti.template(),
):
    """Whether enabled particle j (garment gj) is a contact partner of i (garment gi):
    another particle, and if of the same garment, neither joined to i by a spring nor
    closer than the contact distance ``reach`` m at rest."""
    ok = j != i
    if ok and gi == gj:
        if (rest[i] - rest[j]).norm() < reach:
            ok = False
        elif _excluded(i, j, excl_offsets, excl_indices):
            ok = False
    return ok


@ti.func
def _pair_distance(ri, rj):
    """Contact distance (m) of a pair of particles of contact radii ri, rj m:
    2 max(ri, rj), the coarser sheet's gaps decide (see builder.ModelBuilder)."""
    return 2.0 * ti.max(ri, rj)


@ti.func
def _append(i, j, count, nbr: ti.template()):
    """Append j to the row nbr[i]; returns the new count. Past the row capacity K only
    the count grows: the build reports the longest list it needed and the solver builds
    again with longer rows (no candidate is ever dropped)."""
    if count < nbr.shape[1]:
        nbr[i, count] = j
    return count + 1


@ti.func
def _sort_row(i, count, nbr: ti.template()):
    """Sort nbr[i, :count] (Shell sort, gaps 13, 4, 1: a few hundred steps for a row of
    ~80, where inserting each candidate in order cost ~K^2/4) and drop repeats (a
    candidate comes twice when two runs of cells hash to one bucket group); returns the
    new count. Sorted rows make the contact sums independent of when a list was built."""
    for g in ti.static([13, 4, 1]):
        for k in range(g, count):
            item = nbr[i, k]
            m = k
            while m >= g:
                if nbr[i, m - g] <= item:
                    break
                nbr[i, m] = nbr[i, m - g]
                m -= g
            nbr[i, m] = item
    kept = ti.min(count, 1)
    for k in range(1, count):
        if nbr[i, k] != nbr[i, kept - 1]:
            nbr[i, kept] = nbr[i, k]
            kept += 1
    return kept


@ti.func
def _owns(ri, i, rj, j):
    """Whether particle i (radius ri m) finds the pair (i, j) at a build: the one of larger
    radius does (its search reaches the pair's contact distance), the larger index on a
    tie; the build then adds i to j's list."""
    return rj < ri or (rj == ri and j < i)


@ti.func
def _scan_run(
    i, xi, ri, gi, count, first, last, margin, bucket_items: ti.template(),
    bucket_points: ti.template(), rest: ti.template(), excl_offsets: ti.template(),
    excl_indices: ti.template(), moved: ti.template(), nbr: ti.template(),
):
    """Append the partners of i that i owns (:func:`_owns`), and those whose rows a
    partial build keeps (``moved`` 0, see :func:`_build_lists`), among bucket slots
    [first, last) to its row (sorted later)."""
    for slot in range(first, last):
        q = bucket_points[slot]
        item = bucket_items[slot]
        if _owns(ri, i, q[3], item[0]) or moved[item[0]] == 0:
            reach = _pair_distance(ri, q[3])
            d = xi - ti.Vector([q[0], q[1], q[2]])
            within = reach + margin + LIST_SLACK
            if d.dot(d) < within * within:
                if _may_collide(i, item[0], gi, item[1], reach, rest, excl_offsets,
                                excl_indices):
                    count = _append(i, item[0], count, nbr)
    return count


@ti.func
def _sort_by_bucket(
    x: ti.template(), radius: ti.template(), garment: ti.template(), enabled: ti.template(),
    bucket_of: ti.template(), bucket_start: ti.template(), bucket_items: ti.template(),
    bucket_points: ti.template(), inv_cell, mask,
):
    """Counting sort of the enabled particles by bucket, serial: a few passes over small
    arrays cost less than the barriers of a parallel sort, and slots come out in particle
    order. Bucket b then holds slots [bucket_start[b], bucket_start[b + 1])."""
    ti.loop_config(serialize=True)
    for b in range(mask + 3):
        bucket_start[b] = 0
    ti.loop_config(serialize=True)
    for i in range(x.shape[0]):
        b = -1
        if enabled[i] != 0:
            b = _bucket(_cell_of(x[i], inv_cell), mask)
            bucket_start[b + 2] = bucket_start[b + 2] + 1
        bucket_of[i] = b
    ti.loop_config(serialize=True)
    for b in range(2, mask + 3):
        bucket_start[b] = bucket_start[b] + bucket_start[b - 1]
    ti.loop_config(serialize=True)
    for i in range(x.shape[0]):
        # Here bucket_start[b + 1] is the next free slot of bucket b.
        b = bucket_of[i]
        if b >= 0:
            slot = bucket_start[b + 1]
            bucket_start[b + 1] = slot + 1
            bucket_items[slot] = ti.math.ivec2(i, garment[i])
            # A bucket-ordered copy of (position, radius): scans read contiguous memory.
            bucket_points[slot] = ti.math.vec4(x[i][0], x[i][1], x[i][2], radius[i])


@ti.func
def _find_partners(
    i, x: ti.template(), rest: ti.template(), radius: ti.template(), garment: ti.template(),
    excl_offsets: ti.template(), excl_indices: ti.template(), bucket_start: ti.template(),
    bucket_items: ti.template(), bucket_points: ti.template(), moved: ti.template(),
    nbr: ti.template(), cell, margin, kept_reach, mask,
):
    """Fill nbr[i] with the partners of enabled particle i that :func:`_scan_run` takes;
    returns their count.

    Scans the rows of cells (along x) within max(2 r_i, ``kept_reach``) + ``margin`` m of
    x_i (the contact distance of every pair i owns, or of any pair with a particle whose
    row is kept, plus the margin), each only over the cells its part of the query sphere
    crosses."""
    inv_cell = 1.0 / cell
    xi = x[i]
    ri = radius[i]
    gi = garment[i]
    ci = _cell_of(xi, inv_cell)
    search = ti.max(_pair_distance(ri, ri), kept_reach) + margin + LIST_SLACK
    span = ti.cast(ti.ceil(search * inv_cell), ti.i32)
    count = 0
    for dz in range(-span, span + 1):
        gz = _gap_to_cell(xi[2], ci[2] + dz, cell)
        for dy in range(-span, span + 1):
            gy = _gap_to_cell(xi[1], ci[1] + dy, cell)
            left2 = search * search - gy * gy - gz * gz
            if left2 > 0.0:
                half = ti.sqrt(left2)
                cx = ti.cast(ti.floor((xi[0] - half) * inv_cell), ti.i32)
                last = ti.cast(ti.floor((xi[0] + half) * inv_cell), ti.i32)
                # Runs of cells that stay within one bucket group: contiguous slots.
                while cx <= last:
                    run_end = ti.min(last, cx | (ROW_BUCKETS - 1))
                    b0 = _bucket(ti.Vector([cx, ci[1] + dy, ci[2] + dz]), mask)
                    count = _scan_run(
                        i, xi, ri, gi, count, bucket_start[b0],
                        bucket_start[b0 + run_end - cx + 1], margin, bucket_items,
                        bucket_points, rest, excl_offsets, excl_indices, moved, nbr,
                    )  # fmt: skip
                    cx = run_end + 1
    return count


@ti.func
def _measure_positions(
    stride: ti.template(), x: ti.template(), enabled: ti.template(), spread: ti.template(),
    spread_starts: ti.template(), boxes: ti.template(),
):
    """The BUILD boxes (m) of the enabled positions of each block of particles (``stride``:
    see :func:`_build_lists`)."""
    num_blocks = boxes.shape[1]
    for t in range(SPREAD_TASKS * stride):
        if t % stride != 0:
            continue
        q = t // stride
        for b in range(q * num_blocks // SPREAD_TASKS, (q + 1) * num_blocks // SPREAD_TASKS):
            lo = vec3(1e30)
            hi = vec3(-1e30)
            for k in range(spread_starts[b], spread_starts[b + 1]):
                i = spread[k]
                if enabled[i] != 0:
                    lo = ti.min(lo, x[i])
                    hi = ti.max(hi, x[i])
            boxes[BUILD_LO, b] = lo
            boxes[BUILD_HI, b] = hi


#: A partial build keeps the row of each particle that moved less than this share of the
#: margin since its row was built. Kept particles keep their drift, which the validity
#: check then counts against the margin: two of them close in by at most 2 sqrt(3) times
#: it within their blocks' boxes (0.43 of the margin), so the next check cannot fire on
#: them alone, and the moved ones get most of the margin back.
KEPT_DRIFT = 0.125


@ti.func
def _build_lists(
    stride: ti.template(), x: ti.template(), x_build: ti.template(), rest: ti.template(),
    radius: ti.template(), garment: ti.template(), enabled: ti.template(),
    excl_offsets: ti.template(), excl_indices: ti.template(), bucket_of: ti.template(),
    bucket_start: ti.template(), bucket_items: ti.template(), bucket_points: ti.template(),
    moved: ti.template(), own_count: ti.template(), nbr: ti.template(),
    nbr_count: ti.template(), longest: ti.template(), spread: ti.template(),
    spread_starts: ti.template(), boxes: ti.template(), list_margin: ti.template(), cell,
    margin, contact, partial,
):
    """The work of :func:`build_neighbors`; ``stride`` is CHUNK where its loops run in
    parallel (at the top of a kernel), 1 where they run in a serial loop.

    ``partial`` != 0 (lists valid for the state, built with ``margin`` m, complete): only
    the particles that moved more than KEPT_DRIFT x ``margin`` since their row was built
    get a new row and x_build; the others' rows keep their partners that did not move and
    gain the moved ones within reach. The invariant holds as after a full build: every
    pair missing from the lists was at least its contact distance + margin apart at
    x_build, each particle's position at its last row, so the checks need no change.
    Moved particles search the reach of any pair (``contact``), the kept ones search
    nothing. The rows hold what a full build would give, plus pairs that left reach since,
    so the contact sums (over pairs in reach, by index) are the same."""
    mask = bucket_start.shape[0] - 3
    longest[0] = 0
    list_margin[0] = margin
    drift2 = (KEPT_DRIFT * margin) ** 2
    for i in range(x.shape[0]):
        flag = 1
        if partial != 0:
            d = x[i] - x_build[i]
            flag = ti.cast(enabled[i] != 0 and d.dot(d) > drift2, ti.i32)
        if flag != 0:
            x_build[i] = x[i]
        moved[i] = flag
    _sort_by_bucket(x_build, radius, garment, enabled, bucket_of, bucket_start, bucket_items,
                    bucket_points, 1.0 / cell, mask)
    kept_reach = 0.0
    if partial != 0:
        kept_reach = contact
    for i in range(x.shape[0]):
        count = 0
        if enabled[i] != 0:
            if moved[i] != 0:
                count = _find_partners(i, x_build, rest, radius, garment, excl_offsets,
                                       excl_indices, bucket_start, bucket_items,
                                       bucket_points, moved, nbr, cell, margin, kept_reach,
                                       mask)
            else:  # its partners that did not move (the moved ones add themselves below)
                for k in range(nbr_count[i]):
                    j = nbr[i, k]
                    if moved[j] == 0:
                        nbr[i, count] = j
                        count += 1
        own_count[i] = count
        nbr_count[i] = count
    for i in range(x.shape[0]):
        # Slots below own_count[j] are j's own finds or kept partners, never written here.
        if moved[i] != 0:
            for k in range(ti.min(own_count[i], nbr.shape[1])):
                j = nbr[i, k]
                slot = ti.atomic_add(nbr_count[j], 1)
                if slot < nbr.shape[1]:
                    nbr[j, slot] = i
    for i in range(x.shape[0]):
        count = nbr_count[i]
        ti.atomic_max(longest[0], count)
        # A kept row that gained nothing is still sorted.
        if count <= nbr.shape[1] and (moved[i] != 0 or count != own_count[i]):
            count = _sort_row(i, count, nbr)
        nbr_count[i] = ti.min(count, nbr.shape[1])
    _measure_positions(stride, x_build, enabled, spread, spread_starts, boxes)


@ti.kernel
def build_neighbors(
    x: Vec3Arr,
    x_build: Vec3Arr,
    rest: Vec3Arr,
    radius: FArr,
    garment: IArr,
    enabled: IArr,
    excl_offsets: IArr,
    excl_indices: IArr,
    bucket_of: IArr,
    bucket_start: IArr,
    bucket_items: IVec2Arr,
    bucket_points: ti.types.ndarray(dtype=ti.math.vec4, ndim=1),
    moved: IArr,
    own_count: IArr,
    nbr: IArr2,
    nbr_count: IArr,
    longest: IArr,
    spread: IArr,
    spread_starts: IArr,
    boxes: Vec3Arr2,
    list_margin: FArr,
    contact: ti.f32,
    margin: ti.f32,
    partial: ti.i32,
):
    """Spatial-hash neighbour lists: for each enabled particle i, every enabled particle j that
    may collide with it and lies within 2 max(r_i, r_j) + ``margin`` (+ LIST_SLACK) m, in
    rows of ``nbr`` (N, K); ``longest`` (1,) gets the longest list found: if it exceeds K
    the lists are incomplete and the solver builds again with longer rows. Records x_build =
    x (N,3) m, the margin in ``list_margin`` (1,) m and the boxes of enabled positions per
    block of particles (see ``spread`` at the top of this module) in ``boxes`` (6, B) for
    the validity checks of :func:`lists_excess` and :func:`substep_partitioned`.

    Enabled particles are sorted by bucket (``bucket_start`` (B+2,), B a power of two >=
    ROW_BUCKETS) into ``bucket_items`` (index, garment) and ``bucket_points`` (position m,
    radius m); a hash cell of ``contact`` (twice the largest radius) + ``margin`` m (see
    :func:`_cell`) keeps each scan to 3 x 3 rows. Each pair is found once, by the particle
    that owns it (:func:`_owns`), which searches only as far as its own radius needs: a fine
    garment's particles no longer scan the sphere a coarse garment's contact distance needs.
    ``own_count`` (N,) keeps how many each found; a second pass adds the owner to each
    partner's row (atomic slots, in any order). Rows are then sorted by index, so they do
    not depend on the order candidates were visited or added in: deterministic.

    ``partial`` != 0: rebuild only the rows of the particles that moved (``moved`` (N,)
    gets 1 for them; see :func:`_build_lists`), x_build being each particle's position
    at its row's build.
    """
    _build_lists(CHUNK, x, x_build, rest, radius, garment, enabled, excl_offsets,
                 excl_indices, bucket_of, bucket_start, bucket_items, bucket_points, moved,
                 own_count, nbr, nbr_count, longest, spread, spread_starts, boxes, list_margin,
                 _cell(contact, margin), margin, contact, partial)


@ti.func
def _add_displacement(
    i, lo, hi, x: ti.template(), v: ti.template(), x_build: ti.template(),
    enabled: ti.template(), gravity, h,
):
    """Grow the box [lo, hi] (m) by particle i's displacement since the last neighbour
    build after one more free substep of h s: where the next substep's contact passes
    look (its predicted positions, plus corrections)."""
    if enabled[i] != 0:
        d = x[i] + (v[i] + gravity * h) * h - x_build[i]
        lo = ti.min(lo, d)
        hi = ti.max(hi, d)
    return lo, hi


@ti.func
def _box_gap(lo_a, hi_a, lo_b, hi_b):
    """Distance (m) between the boxes [lo_a, hi_a] and [lo_b, hi_b] (0 if they overlap)."""
    return ti.max(0.0, ti.max(lo_b - hi_a, lo_a - hi_b)).norm()


@ti.func
def _displacement_spread(boxes: ti.template(), disp: ti.template()):
    """Diagonal (m) of the box of every block's displacement box in row ``disp`` (DISP_LO
    or SEEN_LO): how far any two particles may have closed in; 0 with no particle."""
    lo = vec3(1e30)
    hi = vec3(-1e30)
    ti.loop_config(serialize=True)
    for a in range(boxes.shape[1]):
        lo = ti.min(lo, boxes[disp, a])
        hi = ti.max(hi, boxes[disp + 1, a])
    spread = 0.0
    if lo[0] <= hi[0]:
        spread = (hi - lo).norm()
    return spread


@ti.func
def _lists_excess(boxes: ti.template(), margin, contact, disp: ti.template()):
    """Whether the neighbour lists may miss a contact: the excess (m) of the first pair of
    blocks found that may, else a value <= 0. ``disp``: the row of the boxes of
    displacements to judge, DISP_LO (a free substep ahead: whether to build before it)
    or SEEN_LO (what the contact passes read: whether they may have missed a pair).

    For blocks a, b of particles, with boxes of displacement since the build and of
    position at the build (see ``spread`` above): particles i of a and j of b have closed
    in by at most ``bound``, the diagonal of the box of d_i - d_j. A pair missing from
    the lists was at least max(contact + ``margin``, gap(a, b)) m apart, so it cannot be
    in contact (closer than ``contact`` m, the largest contact distance) while ``bound``
    <= max(margin, gap - contact) (less LIST_SLACK for rounding): far-apart blocks never
    force a rebuild. Serial passes that stop at the first offending pair (a parallel one
    would cost a thread wake-up per substep); deterministic.
    """
    nb = boxes.shape[1]
    # The box of all displacements bounds every pair: within the margin (a settled
    # scene), the pairs need no look.
    found = ti.min(0.0, _displacement_spread(boxes, disp) - margin)
    ti.loop_config(serialize=True)
    for a in range(nb):
        if found == 0.0 and boxes[disp, a][0] <= boxes[disp + 1, a][0]:
            for b in range(a, nb):
                if boxes[disp, b][0] <= boxes[disp + 1, b][0]:
                    bound = ti.max(boxes[disp + 1, a] - boxes[disp, b],
                                   boxes[disp + 1, b] - boxes[disp, a]).norm()
                    if bound > margin:
                        gap = _box_gap(boxes[BUILD_LO, a], boxes[BUILD_HI, a],
                                       boxes[BUILD_LO, b], boxes[BUILD_HI, b])
                        excess = bound - ti.max(margin, gap - contact - LIST_SLACK)
                        if excess > 0.0:
                            found = excess
                            break
    return found


@ti.func
def _measure_displacements(
    stride: ti.template(), x: ti.template(), v: ti.template(), x_build: ti.template(),
    enabled: ti.template(), spread: ti.template(), spread_starts: ti.template(),
    boxes: ti.template(), gravity, h,
):
    """The DISP boxes of each block of particles (see :func:`_add_displacement`;
    ``stride``: see :func:`_build_lists`)."""
    num_blocks = boxes.shape[1]
    for t in range(SPREAD_TASKS * stride):
        if t % stride != 0:
            continue
        q = t // stride
        for b in range(q * num_blocks // SPREAD_TASKS, (q + 1) * num_blocks // SPREAD_TASKS):
            lo = vec3(1e30)
            hi = vec3(-1e30)
            for k in range(spread_starts[b], spread_starts[b + 1]):
                i = spread[k]
                lo, hi = _add_displacement(i, lo, hi, x, v, x_build, enabled, gravity, h)
            boxes[DISP_LO, b] = lo
            boxes[DISP_HI, b] = hi


@ti.kernel
def lists_excess(
    x: Vec3Arr, v: Vec3Arr, x_build: Vec3Arr, enabled: IArr, spread: IArr,
    spread_starts: IArr, boxes: Vec3Arr2, list_margin: FArr, gx: ti.f32, gy: ti.f32,
    gz: ti.f32, h: ti.f32, contact: ti.f32,
) -> ti.f32:
    """The check of :func:`_lists_excess` (m; > 0: rebuild) for the current state.

    ``spread`` (N,) particles in block order, ``spread_starts`` (B+1,) where each block
    starts in it, ``boxes`` (6, B) vec3 (see the top of this module), ``list_margin``
    (1,) m the margin the lists were built with; gravity (gx, gy, gz) m/s^2; ``contact``
    m is twice the largest contact radius.
    """
    _measure_displacements(CHUNK, x, v, x_build, enabled, spread, spread_starts, boxes,
                           vec3(gx, gy, gz), h)
    return _lists_excess(boxes, list_margin[0], contact, DISP_LO)


#: m, the largest margin a substep run again is given (see :func:`_redo_margin`).
MAX_REDO_MARGIN = 0.1


@ti.func
def _redo_margin(boxes: ti.template(), margin):
    """The list margin (m) for running again a substep whose contact passes closed
    particles in by more than ``margin`` m although its lists were built at its start:
    the spread of those displacements (SEEN boxes: a bound on how far any two particles
    closed in) with a quarter to spare, at least twice ``margin``, at most
    MAX_REDO_MARGIN."""
    spread = _displacement_spread(boxes, SEEN_LO)
    return ti.min(MAX_REDO_MARGIN, ti.max(2.0 * margin, 1.25 * spread))


@ti.kernel
def redo_margin(boxes: Vec3Arr2, list_margin: FArr) -> ti.f32:
    """:func:`_redo_margin` (m) of the substep just run on lists of ``list_margin`` (1,) m."""
    return _redo_margin(boxes, list_margin[0])


#: A collider's signed distance changes at most 1/ROOM_FACTOR m per m moved: 1 for the
#: analytic shapes and their CSG (exact distances, or max/min of them), up to sqrt(3) for
#: a GridSDF's trilinear interpolation; see :func:`_collide`.
ROOM_FACTOR = 0.5
#: m taken off each particle's room, for the float rounding of the distances.
ROOM_SLACK = 1e-6


@ti.func
def _collide(
    i, x: ti.template(), x_prev: ti.template(), w: ti.template(), props: ti.template(),
    room: ti.template(), ops: ti.template(), prim_i: ti.template(), prim_f: ti.template(),
    grid: ti.template(), coll_i: ti.template(), coll_f: ti.template(), num_colliders,
):
    """Keep particle i ``thickness`` m outside every SDF collider, with Coulomb friction:
    this substep's tangential slip is cancelled while below mu_s times the penetration
    (static), else reduced by mu_k times it (kinetic); a coefficient is the geometric mean
    of the collider's and the cloth's.

    ``room`` (N,) vec4 (position m, room m): where the colliders were last evaluated for
    particle i and how far it may move from there before any could be within its
    thickness (a bound from the distances then, see ROOM_FACTOR). Within its room a
    particle skips the colliders: their push would be zero, so the result is the same
    whatever the rooms hold (a room of -1 forces an evaluation). In a pile most particles
    rest on other cloth, not on the fixture, and a fixture's CSG costs ~0.4 us a particle.
    """
    if w[i] > 0.0:
        r = room[i]
        if (x[i] - vec3(r[0], r[1], r[2])).norm() >= r[3]:
            pi = props[i]
            thickness = pi[PROP_THICKNESS]
            free = 1e30
            for c in range(num_colliders):
                box = _colliders.aabb_distance(c, x[i], coll_f)
                if box <= thickness:
                    sd = _colliders.eval_collider(c, x[i], ops, prim_i, prim_f, grid, coll_i)
                    pen = thickness - sd[0]
                    if pen > 0.0:
                        n = ti.Vector([sd[1], sd[2], sd[3]])
                        xi = x[i] + pen * n
                        rel = xi - x_prev[i]
                        rel_t = rel - rel.dot(n) * n
                        slip2 = rel_t.dot(rel_t)
                        limit = ti.sqrt(coll_f[c, 0]) * pi[PROP_MU_S] * pen
                        scale = 1.0
                        if slip2 > limit * limit:
                            mu_k = ti.sqrt(coll_f[c, 1]) * pi[PROP_MU_K]
                            scale = ti.min(1.0, mu_k * pen / ti.sqrt(slip2))
                        x[i] = xi - scale * rel_t
                        free = 0.0
                    else:
                        free = ti.min(free, -pen * ROOM_FACTOR)
                else:
                    free = ti.min(free, box - thickness)
            room[i] = ti.Vector([x[i][0], x[i][1], x[i][2], free - ROOM_SLACK])


@ti.func
def _begin_iteration(
    i, it: ti.template(), contact_from: ti.template(), x: ti.template(), v: ti.template(),
    x_prev: ti.template(), x_pred: ti.template(), w: ti.template(), dx: ti.template(),
    props: ti.template(), enabled: ti.template(), attach: ti.template(),
    attach_offset: ti.template(), handles: ti.template(), alpha, inv_h, gravity, h,
):
    """Particle i's share of an iteration start: the prediction in the first iteration,
    else the contact correction (m) of the previous iteration's Jacobi pass, if it had one."""
    if ti.static(it == 0):
        _predict(i, x, v, x_prev, x_pred, w, props, enabled, attach, attach_offset, handles,
                 alpha, inv_h, gravity, h)
    elif ti.static(it - 1 >= contact_from):
        x[i] = x[i] + dx[i]


@ti.func
def _finish_particle(
    i, with_contact: ti.template(), correction, x: ti.template(), v: ti.template(),
    x_prev: ti.template(), x_pred: ti.template(), w: ti.template(), props: ti.template(),
    room: ti.template(), ops: ti.template(), prim_i: ti.template(), prim_f: ti.template(),
    grid: ti.template(), coll_i: ti.template(), coll_f: ti.template(), num_colliders, inv_h,
):
    """Last contact ``correction`` (m), collider push-out with friction, then
    v = v* + (x - x*) / h from the predicted velocity and position.

    Why not v = (x - x_prev) / h: the float32 rounding of x (~1e-7 m at 1 m) divided by
    a small h (1e-4 s) is a velocity error (~1e-3 m/s) per substep, biased by the rounding
    direction, that grew with the substep count (free fall lagged 96 mm after 0.5 s at 100
    substeps). The corrections x - x* are small numbers; a free particle's velocity is
    then exact."""
    if ti.static(with_contact):
        x[i] = x[i] + correction
    _collide(i, x, x_prev, w, props, room, ops, prim_i, prim_f, grid, coll_i, coll_f,
             num_colliders)
    v[i] = v[i] + (x[i] - x_pred[i]) * inv_h


@ti.func
def _contact_pass(
    x: ti.template(), x_prev: ti.template(), w: ti.template(), dx: ti.template(),
    props: ti.template(), nbr: ti.template(), nbr_count: ti.template(), hits: ti.template(),
    contacts: ti.template(), read, relaxation,
):
    """Pair-averaged Jacobi cloth contact: dx (N,) m, applied at the start of the next phase.

    The averages use the counts of the pass before (row ``read`` of ``contacts``); this
    pass writes its own to the other row. Counting first would take another pass over
    every neighbour list, and a barrier, per contact pass."""
    for i in x:
        corr, count = _gather_contact(i, x, x_prev, w, props, nbr, nbr_count, hits, contacts,
                                      read)
        dx[i] = corr * relaxation
        contacts[1 - read, i] = count


@ti.kernel
def substep_colored(
    num_colors: ti.template(),
    iterations: ti.template(),
    contact_from: ti.template(),
    x: Vec3Arr,
    v: Vec3Arr,
    x_prev: Vec3Arr,
    x_pred: Vec3Arr,
    w: FArr,
    dx: Vec3Arr,
    lam: FArr,
    props: PropsArr,
    room: Vec4Arr,
    enabled: IArr,
    attach: IArr,
    attach_offset: Vec3Arr,
    handles: Vec4Arr2,
    tether: IArr,
    tether_length: FArr,
    pairs: IVec2Arr,
    params: Vec3Arr,
    color_offsets: IArr,
    nbr: IArr2,
    nbr_count: IArr,
    hits: IArr2,
    contacts: IArr2,
    x_build: Vec3Arr,
    v_start: Vec3Arr,
    spread: IArr,
    spread_starts: IArr,
    boxes: Vec3Arr2,
    list_margin: FArr,
    ops: ti.types.ndarray(),
    prim_i: ti.types.ndarray(),
    prim_f: ti.types.ndarray(),
    grid: ti.types.ndarray(),
    coll_i: ti.types.ndarray(),
    coll_f: ti.types.ndarray(),
    num_colliders: ti.i32,
    alpha: ti.f32,
    gx: ti.f32,
    gy: ti.f32,
    gz: ti.f32,
    h: ti.f32,
    inv_h: ti.f32,
    relaxation: ti.f32,
    read: ti.i32,
    contact: ti.f32,
) -> ti.f32:
    """One XPBD substep of h seconds, fused into one launch (the many-thread schedule):

    1. predict positions under gravity (grasped particles follow their gripper);
    2. ``iterations`` times: project springs colour by colour (Gauss-Seidel across
       colours, parallel within one; damping in the first pass), then, from iteration
       ``contact_from`` on (``iterations``: never), cloth-cloth contact as an averaged
       Jacobi pass over the neighbour lists;
    3. push particles out of the colliders with friction; v = (x - x_prev) / h.

    Returns LISTS_MISSED where the lists were not valid for the positions the contact
    passes read (see :func:`substep_partitioned`), else 0.

    Gravity comes as three scalars (gx, gy, gz) m/s^2: a vector argument costs ~25 us
    per launch in Taichi's Python layer, an ndarray ~7 us, a scalar ~1.5 us.
    """
    inv_h2 = inv_h * inv_h
    gravity = vec3(gx, gy, gz)
    for it in ti.static(range(iterations)):
        if ti.static(it == 0 or it - 1 >= contact_from):
            for i in x:
                if ti.static(it == 0):
                    v_start[i] = v[i]
                _begin_iteration(i, it, contact_from, x, v, x_prev, x_pred, w, dx, props,
                                 enabled, attach, attach_offset, handles, alpha, inv_h,
                                 gravity, h)
        for c in ti.static(range(num_colors)):
            for s in range(color_offsets[c], color_offsets[c + 1]):
                _project_spring(s, x, x_prev, w, pairs, params, lam, inv_h2, h, it == 0)
        for i in x:
            _tether(i, x, w, tether, tether_length, attach, attach_offset, handles, alpha)
            _pull_to_handle(i, x, w, attach, attach_offset, handles, alpha, inv_h2)
        if ti.static(it >= contact_from):
            for b in range(boxes.shape[1]):
                _add_seen(b, it > contact_from, x, x_build, enabled, spread, spread_starts,
                          boxes)
            _contact_pass(x, x_prev, w, dx, props, nbr, nbr_count, hits, contacts,
                          (read + it - contact_from) % 2, relaxation)
    for i in x:
        _finish_particle(i, contact_from < iterations, dx[i], x, v, x_prev, x_pred, w, props,
                         room, ops, prim_i, prim_f, grid, coll_i, coll_f, num_colliders, inv_h)
    result = 0.0
    if ti.static(contact_from < iterations):
        if _lists_excess(boxes, list_margin[0], contact, SEEN_LO) > 0.0:
            result = LISTS_MISSED
    return result


@ti.func
def _add_seen(
    b, more: ti.template(), x: ti.template(), x_build: ti.template(), enabled: ti.template(),
    spread: ti.template(), spread_starts: ti.template(), boxes: ti.template(),
):
    """Grow block b's SEEN box (``more``; else start it) by its enabled particles'
    displacements (m) since the build at the positions ``x`` a contact pass reads."""
    lo = vec3(1e30)
    hi = vec3(-1e30)
    if ti.static(more):
        lo = boxes[SEEN_LO, b]
        hi = boxes[SEEN_HI, b]
    for k in range(spread_starts[b], spread_starts[b + 1]):
        i = spread[k]
        if enabled[i] != 0:
            d = x[i] - x_build[i]
            lo = ti.min(lo, d)
            hi = ti.max(hi, d)
    boxes[SEEN_LO, b] = lo
    boxes[SEEN_HI, b] = hi


@ti.func
def _contact_correction(
    i, x_seen: ti.template(), x_prev: ti.template(), w: ti.template(), props: ti.template(),
    nbr: ti.template(), nbr_count: ti.template(), hits: ti.template(),
    contacts: ti.template(), read, relaxation,
):
    """Pair-averaged Jacobi contact correction (m) of particle i against positions
    ``x_seen``, its count of contacts written to ``contacts[1 - read, i]`` (see
    :func:`_contact_pass`)."""
    corr, count = _gather_contact(i, x_seen, x_prev, w, props, nbr, nbr_count, hits, contacts,
                                  read)
    contacts[1 - read, i] = count
    return corr * relaxation


@ti.func
def _substep_blocks(
    stride: ti.template(), iterations: ti.template(), contact_from: ti.template(),
    x: ti.template(), v: ti.template(), x_prev: ti.template(), x_pred: ti.template(),
    w: ti.template(), x_seen: ti.template(), lam: ti.template(), props: ti.template(),
    room: ti.template(), enabled: ti.template(), attach: ti.template(),
    attach_offset: ti.template(), handles: ti.template(), tether: ti.template(),
    tether_length: ti.template(), pairs: ti.template(), params: ti.template(),
    blocks: ti.template(), nbr: ti.template(), nbr_count: ti.template(), hits: ti.template(),
    contacts: ti.template(), x_build: ti.template(), v_start: ti.template(),
    spread: ti.template(), spread_starts: ti.template(), boxes: ti.template(),
    ops: ti.template(), prim_i: ti.template(), prim_f: ti.template(), grid: ti.template(),
    coll_i: ti.template(), coll_f: ti.template(), num_colliders, alpha, gravity, h, inv_h,
    relaxation, read,
):
    """The work of :func:`substep_partitioned` but its checks; ``stride`` is CHUNK where
    its loops run in parallel (at the top of a kernel), 1 where they run in a serial loop
    (:func:`step_frame_serial`): the same operations in the same order per particle.
    Keeps the velocities at the start in ``v_start`` (the positions are in x_prev), so a
    substep whose contact passes may have missed a pair can be undone."""
    inv_h2 = inv_h * inv_h
    num_blocks = blocks.shape[0] - 2
    n = x.shape[0]
    for it in ti.static(range(iterations)):
        for t in range(num_blocks * stride):
            if t % stride != 0:
                continue
            b = t // stride
            for i in range(blocks[b][0], blocks[b + 1][0]):
                if ti.static(it == 0):
                    v_start[i] = v[i]
                    _predict(i, x, v, x_prev, x_pred, w, props, enabled, attach, attach_offset,
                             handles, alpha, inv_h, gravity, h)
                elif ti.static(it - 1 >= contact_from):
                    x[i] = x[i] + _contact_correction(
                        i, x_seen, x_prev, w, props, nbr, nbr_count, hits, contacts,
                        (read + it - 1 - contact_from) % 2, relaxation)
            for s in range(blocks[b][1], blocks[b + 1][1]):
                _project_spring(s, x, x_prev, w, pairs, params, lam, inv_h2, h, it == 0)
            for i in range(blocks[b][0], blocks[b + 1][0]):
                _tether(i, x, w, tether, tether_length, attach, attach_offset, handles, alpha)
                _pull_to_handle(i, x, w, attach, attach_offset, handles, alpha, inv_h2)
        ti.loop_config(serialize=True)
        for _ in range(1):
            for s in range(blocks[num_blocks][1], blocks[num_blocks + 1][1]):
                _project_spring(s, x, x_prev, w, pairs, params, lam, inv_h2, h, it == 0)
            if ti.static(it >= contact_from):
                # The positions the next contact pass reads, and the box of their
                # displacements since the build per block (over all of the substep's
                # passes): whether the lists held every pair in reach for them.
                for i in range(n):
                    x_seen[i] = x[i]
                for b in range(boxes.shape[1]):
                    _add_seen(b, it > contact_from, x, x_build, enabled, spread,
                              spread_starts, boxes)
    num_spread = boxes.shape[1]
    for t in range(SPREAD_TASKS * stride):
        if t % stride != 0:
            continue
        q = t // stride
        for b in range(q * num_spread // SPREAD_TASKS, (q + 1) * num_spread // SPREAD_TASKS):
            lo = vec3(1e30)
            hi = vec3(-1e30)
            for k in range(spread_starts[b], spread_starts[b + 1]):
                i = spread[k]
                corr = vec3(0.0)
                if ti.static(contact_from < iterations):
                    corr = _contact_correction(
                        i, x_seen, x_prev, w, props, nbr, nbr_count, hits, contacts,
                        (read + iterations - 1 - contact_from) % 2, relaxation)
                _finish_particle(i, contact_from < iterations, corr, x, v, x_prev, x_pred,
                                 w, props, room, ops, prim_i, prim_f, grid, coll_i, coll_f,
                                 num_colliders, inv_h)
                if ti.static(contact_from < iterations):
                    lo, hi = _add_displacement(i, lo, hi, x, v, x_build, enabled, gravity, h)
            boxes[DISP_LO, b] = lo
            boxes[DISP_HI, b] = hi


@ti.kernel
def substep_partitioned(
    iterations: ti.template(),
    contact_from: ti.template(),
    x: Vec3Arr,
    v: Vec3Arr,
    x_prev: Vec3Arr,
    x_pred: Vec3Arr,
    w: FArr,
    x_seen: Vec3Arr,
    lam: FArr,
    props: PropsArr,
    room: Vec4Arr,
    enabled: IArr,
    attach: IArr,
    attach_offset: Vec3Arr,
    handles: Vec4Arr2,
    tether: IArr,
    tether_length: FArr,
    pairs: IVec2Arr,
    params: Vec3Arr,
    blocks: IVec2Arr,
    nbr: IArr2,
    nbr_count: IArr,
    hits: IArr2,
    contacts: IArr2,
    x_build: Vec3Arr,
    v_start: Vec3Arr,
    spread: IArr,
    spread_starts: IArr,
    boxes: Vec3Arr2,
    ops: ti.types.ndarray(),
    prim_i: ti.types.ndarray(),
    prim_f: ti.types.ndarray(),
    grid: ti.types.ndarray(),
    coll_i: ti.types.ndarray(),
    coll_f: ti.types.ndarray(),
    num_colliders: ti.i32,
    alpha: ti.f32,
    gx: ti.f32,
    gy: ti.f32,
    gz: ti.f32,
    h: ti.f32,
    inv_h: ti.f32,
    relaxation: ti.f32,
    read: ti.i32,
    list_margin: FArr,
    contact: ti.f32,
) -> ti.f32:
    """The substep of :func:`substep_colored` on a few CPU threads, with springs in blocks;
    returns the neighbour-list check of :func:`lists_excess` for the next substep (m; > 0:
    rebuild; 0 without cloth contact), or LISTS_MISSED where the lists were not valid for
    the positions this substep's contact passes read (a particle moved further than the
    free substep the check before it predicted, as springs and tethers pull): undo it
    (x = x_prev, v = ``v_start``), build, run it again.

    ``blocks`` (B+2,) of (first particle, first spring): block b owns particles
    [blocks[b][0], blocks[b+1][0]) and springs [blocks[b][1], blocks[b+1][1]) joining
    only them, in colour order; springs [blocks[B][1], blocks[B+1][1]) cross blocks. Each
    iteration, one task per block projects its springs in order (serial Gauss-Seidel; no
    two blocks share a particle), then one serial task the crossing springs: two barriers
    instead of one per colour.

    The Jacobi contact pass needs every particle's position after the springs; instead of
    a parallel pass of its own (a barrier, ~0.1 ms of thread wake-ups on a small VM), the
    serial task copies positions to ``x_seen`` (N,) m and the next block task (or the final
    collider pass) computes its particles' contact corrections from that copy before
    moving them: the same sums, one barrier fewer per iteration.
    """
    _substep_blocks(CHUNK, iterations, contact_from, x, v, x_prev, x_pred, w, x_seen, lam, props,
                    room, enabled, attach, attach_offset, handles, tether, tether_length, pairs,
                    params, blocks, nbr, nbr_count, hits, contacts, x_build, v_start, spread,
                    spread_starts, boxes, ops, prim_i, prim_f, grid, coll_i, coll_f,
                    num_colliders, alpha, vec3(gx, gy, gz), h, inv_h, relaxation, read)
    result = 0.0
    if ti.static(contact_from < iterations):
        margin = list_margin[0]
        if _lists_excess(boxes, margin, contact, SEEN_LO) > 0.0:
            result = LISTS_MISSED
        else:
            result = _lists_excess(boxes, margin, contact, DISP_LO)
    return result


@ti.func
def _undo_substep(x: ti.template(), v: ti.template(), x_prev: ti.template(),
                  v_start: ti.template()):
    """Back to the start of the last substep: x = x_prev, v = v_start (N,) m, m/s."""
    for i in range(x.shape[0]):
        x[i] = x_prev[i]
        v[i] = v_start[i]


@ti.kernel
def undo_substep(x: Vec3Arr, v: Vec3Arr, x_prev: Vec3Arr, v_start: Vec3Arr):
    """:func:`_undo_substep`."""
    _undo_substep(x, v, x_prev, v_start)


@ti.kernel
def copy_frame(
    x: Vec3Arr, v: Vec3Arr, contacts: IArr2, x_out: Vec3Arr, v_out: Vec3Arr,
    contacts_out: IArr2, serial: ti.template(),
):
    """Copy positions (m), velocities (m/s) and the contact counts (2, N) into the *_out
    arrays, in one launch (the crossing guard's frame start; see solver.Solver);
    ``serial``: on the calling thread (SpringSchedule.SERIAL)."""
    ti.loop_config(serialize=serial)
    for i in range(x.shape[0]):
        x_out[i] = x[i]
        v_out[i] = v[i]
        contacts_out[0, i] = contacts[0, i]
        contacts_out[1, i] = contacts[1, i]


@ti.kernel
def step_frame_serial(
    iterations: ti.template(),
    contact_from: ti.template(),
    first: ti.i32,
    substeps: ti.i32,
    lists_state: ti.i32,
    frame_out: IArr,
    x: Vec3Arr,
    v: Vec3Arr,
    x_prev: Vec3Arr,
    x_pred: Vec3Arr,
    w: FArr,
    x_seen: Vec3Arr,
    lam: FArr,
    props: PropsArr,
    room: Vec4Arr,
    enabled: IArr,
    attach: IArr,
    attach_offset: Vec3Arr,
    handles: Vec4Arr2,
    tether: IArr,
    tether_length: FArr,
    pairs: IVec2Arr,
    params: Vec3Arr,
    blocks: IVec2Arr,
    nbr: IArr2,
    nbr_count: IArr,
    hits: IArr2,
    contacts: IArr2,
    x_build: Vec3Arr,
    v_start: Vec3Arr,
    spread: IArr,
    spread_starts: IArr,
    boxes: Vec3Arr2,
    rest: Vec3Arr,
    radius: FArr,
    garment: IArr,
    excl_offsets: IArr,
    excl_indices: IArr,
    bucket_of: IArr,
    bucket_start: IArr,
    bucket_items: IVec2Arr,
    bucket_points: ti.types.ndarray(dtype=ti.math.vec4, ndim=1),
    moved: IArr,
    own_count: IArr,
    longest: IArr,
    list_margin: FArr,
    ops: ti.types.ndarray(),
    prim_i: ti.types.ndarray(),
    prim_f: ti.types.ndarray(),
    grid: ti.types.ndarray(),
    coll_i: ti.types.ndarray(),
    coll_f: ti.types.ndarray(),
    num_colliders: ti.i32,
    gx: ti.f32,
    gy: ti.f32,
    gz: ti.f32,
    h: ti.f32,
    inv_h: ti.f32,
    relaxation: ti.f32,
    read: ti.i32,
    margin: ti.f32,
    contact: ti.f32,
):
    """Substeps ``first`` .. ``substeps - 1`` of a frame of :func:`substep_partitioned`
    substeps, with the neighbour-list checks and builds between them, in one launch on
    one thread: the same operations in the same order as those launches, without the
    ~0.3 ms per substep of launches and thread wake-ups (small piles, or one thread).

    ``lists_state``: 0 the lists are invalid (build first), 1 valid (check first), 2 just
    built. ``read`` is the contact-count row of the frame's first substep (it alternates
    per contact pass). Lists are built with ``margin`` m, or a wider one for a substep
    run again (see :func:`_redo_margin`); ``list_margin`` (1,) m holds the margin of the
    lists held. ``frame_out`` (8,) gets the substep it stopped at (``substeps``: done;
    less: a build found a list longer than the rows of ``nbr``, so the lists are invalid:
    grow the rows, build with ``list_margin`` and call again from there with state 2), the
    state of the lists after it (0 or 1), the builds that fitted, the longest list built,
    the substeps run again (see LISTS_MISSED), the builds of a wider margin for them and
    the substeps kept although their last run still found its lists invalid (after
    MAX_SUBSTEP_RUNS runs), and how many of the builds were partial (valid lists of the
    margin, so only the moved particles' rows were built: see :func:`_build_lists`).
    """
    gravity = vec3(gx, gy, gz)
    with_lists = ti.static(contact_from < iterations)
    passes = iterations - contact_from
    sub = first
    check = lists_state == 1
    valid = lists_state != 0
    fresh = lists_state == 2  # the lists were built at this substep's start
    builds = 0
    partials = 0
    most = 0
    redos = 0
    widened = 0
    missed = 0
    runs = 0  # of this substep so far
    build_margin = margin
    stopped = substeps
    excess = 0.0
    while sub < substeps:
        if ti.static(with_lists):
            if check:
                _measure_displacements(1, x, v, x_build, enabled, spread, spread_starts,
                                       boxes, gravity, h)
                excess = _lists_excess(boxes, list_margin[0], contact, DISP_LO)
                check = False
            if not valid or excess > 0.0:
                # Valid lists of this margin need only the moved particles' rows anew.
                partial = ti.cast(valid and build_margin == list_margin[0], ti.i32)
                _build_lists(1, x, x_build, rest, radius, garment, enabled, excl_offsets,
                             excl_indices, bucket_of, bucket_start, bucket_items,
                             bucket_points, moved, own_count, nbr, nbr_count, longest, spread,
                             spread_starts, boxes, list_margin, _cell(contact, build_margin),
                             build_margin, contact, partial)
                fresh = True
                most = ti.max(most, longest[0])
                valid = longest[0] <= nbr.shape[1]
                if not valid:
                    stopped = sub
                    break
                builds += 1
                partials += partial
        alpha = ti.cast(sub + 1, ti.f32) / ti.cast(substeps, ti.f32)
        _substep_blocks(1, iterations, contact_from, x, v, x_prev, x_pred, w, x_seen, lam,
                        props, room, enabled, attach, attach_offset, handles, tether, tether_length,
                        pairs, params, blocks, nbr, nbr_count, hits, contacts, x_build, v_start,
                        spread, spread_starts, boxes, ops, prim_i, prim_f, grid, coll_i, coll_f,
                        num_colliders, alpha, gravity, h, inv_h, relaxation,
                        (read + sub * passes) % 2)
        runs += 1
        again = False
        if ti.static(with_lists):
            lists_margin = list_margin[0]
            if _lists_excess(boxes, lists_margin, contact, SEEN_LO) > 0.0:
                if runs < MAX_SUBSTEP_RUNS:  # undo it (see LISTS_MISSED), build, again
                    if fresh:
                        build_margin = _redo_margin(boxes, lists_margin)
                        widened += 1
                    _undo_substep(x, v, x_prev, v_start)
                    redos += 1
                    valid = False
                    again = True
                else:
                    missed += 1
                    valid = False  # not valid for what comes next either
            else:  # the substep stands: the check for the next one
                excess = _lists_excess(boxes, lists_margin, contact, DISP_LO)
        if not again:
            sub += 1
            runs = 0
            build_margin = margin
        fresh = False
    frame_out[0] = stopped
    frame_out[1] = ti.cast(valid, ti.i32)
    frame_out[2] = builds
    frame_out[3] = most
    frame_out[4] = redos
    frame_out[5] = widened
    frame_out[6] = missed
    frame_out[7] = partials
