/* _dopri5.h: an adaptive Dormand-Prince 5(4) integrator for small ODEs, in plain C99.
 *
 * Initial step, error norm and step-size control are those of SciPy's RK45
 * (scipy/integrate/_ivp/rk.py, RungeKutta._step_impl, and common.select_initial_step), so
 * that the same tolerances mean the same thing, and take the same steps, on both paths:
 * - the error norm is the RMS of the error scaled by atol_i + rtol * max(|y_i|, |y_new_i|);
 * - a step is accepted iff that norm is < 1 (a norm of exactly 1 is rejected);
 * - the next step is h * min(10, 0.9 * norm^(-1/5)) (10 for a zero norm), but never larger
 *   than h once a step has been rejected on the way to this accepted one (no growth after a
 *   rejection); a rejected step shrinks by max(0.2, 0.9 * norm^(-1/5));
 * - the step may not fall below 10 ulps of t (SciPy's min_step).
 * Outputs between steps come from the method's 4th-order continuous extension (the
 * interpolant SciPy's RK45 uses); only the last step is shortened, to end exactly at the
 * final time.  No allocation: the caller passes every buffer.
 */
#ifndef BELLOWPAIR_DOPRI5_H
#define BELLOWPAIR_DOPRI5_H

#include <math.h>

/* The largest system: an includer may set it (the extension sets its closed loop's size). */
#ifndef BP_DOPRI5_MAX_N
#define BP_DOPRI5_MAX_N 8
#endif

/* f(t, y, dydt, ctx) -> 0 on success, non-zero to stop the integration with that code. */
typedef int (*bp_rhs_t)(double t, const double *y, double *dydt, void *ctx);

typedef struct {
    long nfev, naccept, nreject;
    double t; /* the time reached (the last accepted step) */
} bp_dopri5_stats;

static double bp_rms(int n, const double *v, const double *scale) {
    double s = 0.0;
    for (int i = 0; i < n; i++) {
        double r = v[i] / scale[i];
        s += r * r;
    }
    return sqrt(s / n);
}

/* Dense-output coefficients P[stage][power - 1] of Dormand-Prince 5(4) (as in SciPy). */
static const double bp_dopri5_P[7][4] = {
    {1.0, -8048581381.0 / 2820520608, 8663915743.0 / 2820520608,
     -12715105075.0 / 11282082432},
    {0.0, 0.0, 0.0, 0.0},
    {0.0, 131558114200.0 / 32700410799, -68118460800.0 / 10900136933,
     87487479700.0 / 32700410799},
    {0.0, -1754552775.0 / 470086768, 14199869525.0 / 1410260304,
     -10690763975.0 / 1880347072},
    {0.0, 127303824393.0 / 49829197408, -318862633887.0 / 49829197408,
     701980252875.0 / 199316789632},
    {0.0, -282668133.0 / 205662961, 2019193451.0 / 616988883, -1453857185.0 / 822651844},
    {0.0, 40617522.0 / 29380423, -110615467.0 / 29380423, 69997945.0 / 29380423}};

/* Integrate y' = f(t, y) from t_out[0] (y holds the initial state) through every t_out[k];
 * y_out receives n_out rows of n values.  Returns 0, the RHS's non-zero code, -1 if
 * max_steps is exceeded, -2 if the step size falls below SciPy's min_step, or -3 if n is
 * not in [1, BP_DOPRI5_MAX_N] or n_out < 1. */
static int bp_dopri5(int n, bp_rhs_t f, void *ctx, double *y, const double *t_out, long n_out,
                     double *y_out, double rtol, const double *atol, long max_steps,
                     bp_dopri5_stats *stats) {
    static const double c2 = 1.0 / 5, c3 = 3.0 / 10, c4 = 4.0 / 5, c5 = 8.0 / 9;
    static const double a21 = 1.0 / 5;
    static const double a31 = 3.0 / 40, a32 = 9.0 / 40;
    static const double a41 = 44.0 / 45, a42 = -56.0 / 15, a43 = 32.0 / 9;
    static const double a51 = 19372.0 / 6561, a52 = -25360.0 / 2187, a53 = 64448.0 / 6561,
                        a54 = -212.0 / 729;
    static const double a61 = 9017.0 / 3168, a62 = -355.0 / 33, a63 = 46732.0 / 5247,
                        a64 = 49.0 / 176, a65 = -5103.0 / 18656;
    static const double b1 = 35.0 / 384, b3 = 500.0 / 1113, b4 = 125.0 / 192,
                        b5 = -2187.0 / 6784, b6 = 11.0 / 84;
    static const double e1 = 71.0 / 57600, e3 = -71.0 / 16695, e4 = 71.0 / 1920,
                        e5 = -17253.0 / 339200, e6 = 22.0 / 525, e7 = -1.0 / 40;
    double k1[BP_DOPRI5_MAX_N], k2[BP_DOPRI5_MAX_N], k3[BP_DOPRI5_MAX_N], k4[BP_DOPRI5_MAX_N],
        k5[BP_DOPRI5_MAX_N], k6[BP_DOPRI5_MAX_N], k7[BP_DOPRI5_MAX_N];
    double yt[BP_DOPRI5_MAX_N], yn[BP_DOPRI5_MAX_N], err[BP_DOPRI5_MAX_N], sc[BP_DOPRI5_MAX_N];
    int rc;
    if (n < 1 || n > BP_DOPRI5_MAX_N || n_out < 1) return -3;
    stats->nfev = stats->naccept = stats->nreject = 0;
    double t = t_out[0];
    stats->t = t;
    for (int i = 0; i < n; i++) y_out[i] = y[i];
    if (n_out == 1) return 0;
    if ((rc = f(t, y, k1, ctx)) != 0) return rc;
    stats->nfev++;

    /* Initial step as in SciPy's select_initial_step (order 5). */
    for (int i = 0; i < n; i++) sc[i] = atol[i] + rtol * fabs(y[i]);
    double d0 = bp_rms(n, y, sc), d1 = bp_rms(n, k1, sc);
    const double t_end = t_out[n_out - 1];
    const double interval = t_end - t;
    double h0 = (d0 < 1e-5 || d1 < 1e-5) ? 1e-6 : 0.01 * d0 / d1;
    h0 = fmin(h0, interval);
    for (int i = 0; i < n; i++) yt[i] = y[i] + h0 * k1[i];
    if ((rc = f(t + h0, yt, k2, ctx)) != 0) return rc;
    stats->nfev++;
    for (int i = 0; i < n; i++) err[i] = (k2[i] - k1[i]) / h0;
    double d2 = bp_rms(n, err, sc);
    double dmax = d1 > d2 ? d1 : d2;
    double h1 = dmax <= 1e-15 ? fmax(1e-6, h0 * 1e-3) : pow(0.01 / dmax, 1.0 / 5);
    double h = fmin(fmin(100 * h0, h1), interval);

    long k = 1;
    int rejected = 0; /* a step was rejected since the last accepted one */
    while (k < n_out) {
        if (stats->naccept + stats->nreject >= max_steps) return -1;
        /* SciPy's min_step = 10 |nextafter(t, +inf) - t|: a new step starts at least that
         * long; a step that rejections shrink below it fails.  Checked before the last
         * step is shortened to land on t_end. */
        const double min_step = 10 * fabs(nextafter(t, INFINITY) - t);
        if (h < min_step) {
            if (rejected) return -2;
            h = min_step;
        }
        int lands = 0;
        double step = h;
        if (t + step >= t_end) {
            step = t_end - t;
            lands = 1;
        }
        for (int i = 0; i < n; i++) yt[i] = y[i] + step * a21 * k1[i];
        if ((rc = f(t + c2 * step, yt, k2, ctx)) != 0) return rc;
        for (int i = 0; i < n; i++) yt[i] = y[i] + step * (a31 * k1[i] + a32 * k2[i]);
        if ((rc = f(t + c3 * step, yt, k3, ctx)) != 0) return rc;
        for (int i = 0; i < n; i++)
            yt[i] = y[i] + step * (a41 * k1[i] + a42 * k2[i] + a43 * k3[i]);
        if ((rc = f(t + c4 * step, yt, k4, ctx)) != 0) return rc;
        for (int i = 0; i < n; i++)
            yt[i] = y[i] + step * (a51 * k1[i] + a52 * k2[i] + a53 * k3[i] + a54 * k4[i]);
        if ((rc = f(t + c5 * step, yt, k5, ctx)) != 0) return rc;
        for (int i = 0; i < n; i++)
            yt[i] = y[i] + step * (a61 * k1[i] + a62 * k2[i] + a63 * k3[i] + a64 * k4[i] +
                                   a65 * k5[i]);
        if ((rc = f(t + step, yt, k6, ctx)) != 0) return rc;
        for (int i = 0; i < n; i++)
            yn[i] = y[i] + step * (b1 * k1[i] + b3 * k3[i] + b4 * k4[i] + b5 * k5[i] +
                                   b6 * k6[i]);
        if ((rc = f(t + step, yn, k7, ctx)) != 0) return rc;
        stats->nfev += 6;
        for (int i = 0; i < n; i++) {
            err[i] = step * (e1 * k1[i] + e3 * k3[i] + e4 * k4[i] + e5 * k5[i] + e6 * k6[i] +
                             e7 * k7[i]);
            sc[i] = atol[i] + rtol * fmax(fabs(y[i]), fabs(yn[i]));
        }
        double en = bp_rms(n, err, sc);
        if (en < 1.0) {
            stats->naccept++;
            double t_new = lands ? t_end : t + step;
            /* Outputs inside (t, t_new]: the continuous extension; the end point exactly. */
            while (k < n_out && (t_out[k] <= t_new || lands)) {
                if (k == n_out - 1 && lands) {
                    for (int i = 0; i < n; i++) y_out[k * n + i] = yn[i];
                } else {
                    double sg = (t_out[k] - t) / step, pw[4];
                    pw[0] = sg;
                    pw[1] = sg * sg;
                    pw[2] = pw[1] * sg;
                    pw[3] = pw[2] * sg;
                    const double *ks[7] = {k1, k2, k3, k4, k5, k6, k7};
                    for (int i = 0; i < n; i++) {
                        double acc = 0.0;
                        for (int j = 0; j < 7; j++) {
                            const double *P = bp_dopri5_P[j];
                            acc += ks[j][i] * (P[0] * pw[0] + P[1] * pw[1] + P[2] * pw[2] +
                                               P[3] * pw[3]);
                        }
                        y_out[k * n + i] = y[i] + step * acc;
                    }
                }
                k++;
            }
            t = t_new;
            stats->t = t;
            for (int i = 0; i < n; i++) {
                y[i] = yn[i];
                k1[i] = k7[i]; /* first same as last */
            }
            double fac = en == 0.0 ? 10.0 : fmin(10.0, 0.9 * pow(en, -1.0 / 5));
            if (rejected) fac = fmin(1.0, fac); /* no growth right after a rejection */
            rejected = 0;
            h = step * fac;
        } else {
            stats->nreject++;
            rejected = 1;
            h = step * fmax(0.2, 0.9 * pow(en, -1.0 / 5));
        }
    }
    return 0;
}

#endif
