"""Leo's voltage motors inside Bullet's substeps: a PyBullet plugin compiled from C at first use.

A Python loop over 25 substeps costs about 125 calls into PyBullet per control step. The plugin does
the same work in Bullet's own pre-tick callback instead, so one ``stepSimulation`` call with
``numSubSteps = 25`` makes a control step. Per substep it reads the joint states, forms the
synchronised rates, swaps Bullet's Coriolis torque by two inverse-dynamics calls and applies the motor
torque (the scheme is described in ``bullet.py``).

The motor model and friction come from ``mpmlctl.leo.friction`` through CasADi's code generator, the
same formulas as the CasADi model; the plugin glue calls Bullet's C API (exported by the pybullet
module, which the plugin links against). Plant and plugin share one ``MotorState`` struct, owned by
the plant: its address goes to the plugin once, as text, through ``executePluginCommand``.
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import casadi as ca
import pybullet as pb

from mpmlctl.errors import RunError
from mpmlctl.leo import dynamics
from mpmlctl.leo.compiled import compile_source
from mpmlctl.leo.friction import CASADI, AnyFriction, ThermalFriction

POSTFIX = "_leo_motors"
"""Suffix of the plugin's entry points (``initPlugin_leo_motors`` and so on)."""

_Double4 = ctypes.c_double * 4


class MotorState(ctypes.Structure):
    """What plant and plugin share; the C twin is ``LeoMotors`` in ``_GLUE`` (same field order)."""

    _fields_ = [
        ("body", ctypes.c_int),
        ("first", ctypes.c_int),  # 1: the next substep is the first after a reset (no earlier rates)
        ("tick", ctypes.c_int),  # substeps done in this control step; the plant sets 0 before each
        ("error", ctypes.c_int),  # set by the plugin when a Bullet call fails (1 state, 2 dynamics)
        ("angle_index", ctypes.c_int * 4),  # where Bullet's state keeps each joint's angle (qIndex)
        ("rate_index", ctypes.c_int * 4),  # and its rate and torque (uIndex)
        ("h", ctypes.c_double),  # substep, s
        ("volts", _Double4),  # this control step's voltages, V
        ("volts_prev", _Double4),  # the previous control step's voltages, V
        ("rest_torque", _Double4),  # gravity torque at the reset pose, Nm
        ("rate_prev", _Double4),  # Bullet's rates before the last substep, rad/s
        ("temperature", _Double4),  # motor temperatures, degC
        ("applied", _Double4),  # joint torque added so far in this stepSimulation call, Nm
    ]


_GLUE = r"""
#include <stdlib.h>
#include <string.h>

/* From Bullet's PhysicsClientC_API.h, SharedMemoryPublic.h and b3PluginContext.h (leading fields only). */
typedef struct b3PhysicsClientHandle__* b3PhysicsClientHandle;
typedef struct b3SharedMemoryCommandHandle__* b3SharedMemoryCommandHandle;
typedef struct b3SharedMemoryStatusHandle__* b3SharedMemoryStatusHandle;
struct b3PluginContext { b3PhysicsClientHandle m_physClient; void* m_userPointer; };
struct b3PluginArguments { char m_text[1024]; };
b3SharedMemoryStatusHandle b3SubmitClientCommandAndWaitStatus(b3PhysicsClientHandle, b3SharedMemoryCommandHandle);
b3SharedMemoryCommandHandle b3RequestActualStateCommandInit(b3PhysicsClientHandle, int);
int b3GetStatusActualState(b3SharedMemoryStatusHandle, int*, int*, int*, const double**, const double**,
                           const double**, const double**);
b3SharedMemoryCommandHandle b3CalculateInverseDynamicsCommandInit2(
    b3PhysicsClientHandle, int, const double*, int, const double*, const double*, int);
int b3GetStatusInverseDynamicsJointForces(b3SharedMemoryStatusHandle, int*, int*, double*);
b3SharedMemoryCommandHandle b3JointControlCommandInit2(b3PhysicsClientHandle, int, int);
int b3JointControlSetDesiredForceTorque(b3SharedMemoryCommandHandle, int, double);

#define BULLET_PLUGIN_API_VERSION 202010061 /* SHARED_MEMORY_MAGIC_NUMBER of the plugin API */
#define CONTROL_MODE_TORQUE 1

typedef struct {
  int body, first, tick, error;
  int angle_index[4], rate_index[4];
  double h;
  double volts[4], volts_prev[4], rest_torque[4], rate_prev[4], temperature[4], applied[4];
} LeoMotors;

/* Motor torques (Nm) for rates w at voltages u; advances the temperatures by dt. */
static void motor(LeoMotors* s, const double* w, const double* slip, const double* u, double dt, double* tau) {
  const double* arg[LEO_SZ_ARG];
  double* res[LEO_SZ_RES];
  casadi_int iw[LEO_SZ_IW + 1];
  double work[LEO_SZ_W + 1], t_next[4];
  arg[0] = w; arg[1] = slip; arg[2] = u; arg[3] = s->temperature; arg[4] = &dt;
  res[0] = tau; res[1] = t_next;
  leo_bullet_motor(arg, res, iw, work, 0);
  memcpy(s->temperature, t_next, sizeof t_next);
}

/* Bias torque (Coriolis minus gravity, Nm) at (q, v); 0 on failure. */
static int bias(b3PhysicsClientHandle c, int body, const double* q, const double* v, double* out) {
  const double zero[4] = {0.0, 0.0, 0.0, 0.0};
  int id, n = 0;
  b3SharedMemoryStatusHandle st =
      b3SubmitClientCommandAndWaitStatus(c, b3CalculateInverseDynamicsCommandInit2(c, body, q, 4, v, zero, 4));
  return b3GetStatusInverseDynamicsJointForces(st, &id, &n, out) && n == 4;
}

int initPlugin_leo_motors(struct b3PluginContext* ctx) {
  ctx->m_userPointer = 0;
  return BULLET_PLUGIN_API_VERSION;
}

void exitPlugin_leo_motors(struct b3PluginContext* ctx) { ctx->m_userPointer = 0; }

/* The text argument is the decimal address of the plant's LeoMotors. */
int executePluginCommand_leo_motors(struct b3PluginContext* ctx, const struct b3PluginArguments* args) {
  ctx->m_userPointer = (void*)(size_t)strtoull(args->m_text, 0, 10);
  return 0;
}

int preTickPluginCallback_leo_motors(struct b3PluginContext* ctx) {
  LeoMotors* s = (LeoMotors*)ctx->m_userPointer;
  b3PhysicsClientHandle c = ctx->m_physClient;
  const double *frame, *angles, *rates, *reactions;
  int id, n_angles = 0, n_rates = 0;
  double q[4], v[4], w[4], fix[4] = {0.0, 0.0, 0.0, 0.0}, tau[4], old[4], lag[4], lead[4];
  int j;
  if (!s || s->error) return 0;
  b3SharedMemoryStatusHandle st = b3SubmitClientCommandAndWaitStatus(c, b3RequestActualStateCommandInit(c, s->body));
  if (!b3GetStatusActualState(st, &id, &n_angles, &n_rates, &frame, &angles, &rates, &reactions) ||
      n_angles <= s->angle_index[3] || n_rates <= s->rate_index[3]) {
    s->error = 1;
    return 0;
  }
  for (j = 0; j < 4; j++) {
    q[j] = angles[s->angle_index[j]];
    v[j] = rates[s->rate_index[j]];
  }
  if (s->first) { /* at rest after a reset: Bullet's rates are exact */
    memcpy(w, v, sizeof v);
  } else { /* swap Bullet's Coriolis torque at its lagging rates for the one at the synchronised rates */
    for (j = 0; j < 4; j++) w[j] = 1.5 * v[j] - 0.5 * s->rate_prev[j];
    if (!bias(c, s->body, q, v, lag) || !bias(c, s->body, q, w, lead)) { s->error = 2; return 0; }
    for (j = 0; j < 4; j++) fix[j] = lag[j] - lead[j];
  }
  if (s->tick > 0) {
    motor(s, w, v, s->volts, s->h, tau);
  } else if (s->first) { /* half kick from rest */
    motor(s, w, v, s->volts, s->h, tau);
    for (j = 0; j < 4; j++) tau[j] = 0.5 * (tau[j] + s->rest_torque[j]);
  } else { /* the voltage jumps half-way through this leapfrog kick */
    motor(s, w, v, s->volts_prev, 0.5 * s->h, old);
    motor(s, w, v, s->volts, 0.5 * s->h, tau);
    for (j = 0; j < 4; j++) tau[j] = 0.5 * (old[j] + tau[j]);
  }
  /* Bullet clears joint torques once per stepSimulation call, not per substep: add the change only */
  if (s->tick == 0) memset(s->applied, 0, sizeof s->applied);
  b3SharedMemoryCommandHandle cmd = b3JointControlCommandInit2(c, s->body, CONTROL_MODE_TORQUE);
  for (j = 0; j < 4; j++) {
    double total = tau[j] + fix[j];
    b3JointControlSetDesiredForceTorque(cmd, s->rate_index[j], total - s->applied[j]);
    s->applied[j] = total;
  }
  b3SubmitClientCommandAndWaitStatus(c, cmd);
  memcpy(s->rate_prev, v, sizeof v);
  s->first = 0;
  s->tick++;
  return 0;
}
"""


def motor_function(friction: AnyFriction) -> ca.Function:
    """``leo_bullet_motor(rate, slip, u, temperature, dt) -> (torque, temperature_next)`` in SX.

    The motor formula at ``rate`` (rad/s), the friction's tanh at ``slip`` (rad/s), temperatures
    advanced by one explicit Euler step of ``dt`` s (unchanged without thermal friction).
    """
    rate, slip, u, temperature = (ca.SX.sym(name, 4) for name in ("rate", "slip", "u", "temperature"))
    dt = ca.SX.sym("dt")
    if isinstance(friction, ThermalFriction):  # the magnitude at the rate, only the tanh at the slip
        loss = friction.magnitude(rate, u, temperature, CASADI) * ca.tanh(friction.sharpness * slip)
    else:
        loss = friction.loss(slip, u, temperature, CASADI)
    u_eff = u - loss
    torque = dynamics.motor_torque(u_eff, rate)
    heated = temperature + dt * friction.temperature_rate(rate, u_eff, temperature)
    return ca.Function("leo_bullet_motor", [rate, slip, u, temperature, dt], [torque, heated])


def plugin_source(friction: AnyFriction) -> str:
    """The plugin's C: the generated motor function, its work sizes, then the glue."""
    f = motor_function(friction)
    generator = ca.CodeGenerator("leo_bullet_motor.c", {"with_header": False, "casadi_int": "long long int"})
    generator.add(f)
    sizes = "".join(
        f"#define LEO_SZ_{name} {size}\n"
        for name, size in (("ARG", f.sz_arg()), ("RES", f.sz_res()), ("IW", f.sz_iw()), ("W", f.sz_w()))
    )
    # static: pybullet opens plugins with RTLD_GLOBAL, so an exported leo_bullet_motor of a plugin
    # loaded earlier (another friction model) would take the place of this one
    return "#define CASADI_SYMBOL_EXPORT static\n" + generator.dump() + sizes + _GLUE


def build_plugin(friction: AnyFriction) -> Path:
    """Compile (or find in the cache) the plugin for ``friction``; RunError without a C compiler."""
    library = compile_source("leo_bullet_motors", plugin_source(friction), link=[str(Path(pb.__file__).resolve())])
    if library is None:
        raise RunError("pybullet plant: its motor plugin needs a C compiler; install gcc or set CC")
    return library
