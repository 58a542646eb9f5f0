"""Signal kernels: longitudinal tire-force observer (22), friction circle (25), low-pass filter (51).

Discretisation of (22): Tustin (bilinear). It is exact for the filter's response to a ramp, which a
zero-order hold is not: ZOH of the derivative term over-reads a constant wheel acceleration by a factor
w_d T / (1 - exp(-w_d T)) (about 1.3 at w_d = 60 rad/s, T = 10 ms).
"""
import math

from numba import njit


@njit(cache=True)
def tustin_lowpass_coefficients(cutoff, dt):
    """First-order low-pass w_c/(s + w_c) by Tustin: y_k = b (u_k + u_{k-1}) + a y_{k-1}.

    cutoff [rad/s], dt [s] -> (b, a) [-].
    """
    half = 0.5 * cutoff * dt
    return half / (1.0 + half), (1.0 - half) / (1.0 + half)


@njit(cache=True)
def tustin_lowpass_step(memory, index, u, b, a):
    """One step of the Tustin low-pass in transposed direct form II; memory[index] is its one state."""
    y = b * u + memory[index]
    memory[index] = b * u + a * y
    return y


@njit(cache=True)
def tustin_lowpass_prime(memory, index, u, b):
    """Set the low-pass memory so that it starts at steady state with output u."""
    memory[index] = (1.0 - b) * u


@njit(cache=True)
def force_observer_prime(memory, wheel, torque, wheel_speed, cutoff, dt):
    """Start wheel ``wheel``'s observer at steady state (no derivative kick on the first cycle)."""
    b, _ = tustin_lowpass_coefficients(cutoff, dt)
    tustin_lowpass_prime(memory, 2 * wheel, torque, b)
    tustin_lowpass_prime(memory, 2 * wheel + 1, wheel_speed, b)


@njit(cache=True)
def force_observer_step(memory, wheel, torque, wheel_speed, radius, wheel_inertia, cutoff, dt):
    """Longitudinal tire force (22) [N]: F = LPF(T/r) - (I_w/r) HPF-derivative(omega).

    (22): F(s) = w_d/(s + w_d) (T - I_w s omega)/r. The derivative never uses a raw finite difference:
    w_d s/(s + w_d) omega = w_d (omega - LPF(omega)). torque [N m], wheel_speed [rad/s], radius [m],
    wheel_inertia [kg m^2], cutoff w_d [rad/s], dt [s]. memory[2 wheel : 2 wheel + 2] holds the two
    low-pass states.
    """
    b, a = tustin_lowpass_coefficients(cutoff, dt)
    filtered_torque = tustin_lowpass_step(memory, 2 * wheel, torque, b, a)
    filtered_speed = tustin_lowpass_step(memory, 2 * wheel + 1, wheel_speed, b, a)
    wheel_acceleration = cutoff * (wheel_speed - filtered_speed)
    return (filtered_torque - wheel_inertia * wheel_acceleration) / radius


@njit(cache=True)
def friction_circle_clamp(longitudinal_force, lateral_force, vertical_force, friction_coefficient):
    """Clamp F_x so that F_x^2 + F_y^2 <= (mu F_z)^2 (25) [N]. A tire without load (F_z <= 0: lifted) has no F_x."""
    limit = friction_coefficient * max(vertical_force, 0.0)
    room = limit * limit - lateral_force * lateral_force
    if room <= 0.0:
        return 0.0
    bound = math.sqrt(room)
    if longitudinal_force > bound:
        return bound
    if longitudinal_force < -bound:
        return -bound
    return longitudinal_force


@njit(cache=True)
def lowpass51(previous, u, time_constant, sample_time):
    """First-order low-pass (51) with K = 1: y_k = T_c/(T + T_c) u_k + T/(T + T_c) y_{k-1}.

    The paper's T = 50.5 s, T_c = 30.5 s are garbled (ERRATA): T is a time constant [s] of tens of ms,
    T_c the loop's sample time [s].
    """
    total = time_constant + sample_time
    return (sample_time / total) * u + (time_constant / total) * previous
