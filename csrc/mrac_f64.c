#include <math.h>
#include <stddef.h>
#include "cdefs/mrac_f64.h"

static double clip(double x, double lo, double hi, long *clamps)
{
    if (x < lo) { ++*clamps; return lo; }
    if (x > hi) { ++*clamps; return hi; }
    return x;
}

void mrac_f64_step(const mrac_f64_params *p, mrac_f64_state *s, double uc, double y,
                   double *u, double *e, double *ym)
{
    double err = y - s->ym;
    double scale = p->normalized ? p->gamma * p->ts / (p->alpha + s->f1 * s->f1 + s->f2 * s->f2)
                                 : p->gamma * p->ts;
    double th1 = clip(s->theta1 - scale * s->f1 * err, p->th1_lo, p->th1_hi, &s->clamps);
    double th2 = clip(s->theta2 + scale * s->f2 * err, p->th2_lo, p->th2_hi, &s->clamps);
    *u = th1 * uc - th2 * y;
    *e = err;
    *ym = s->ym;
    s->theta1 = th1;
    s->theta2 = th2;
    s->ym = p->p * s->ym + p->km * uc;
    s->f1 = p->p * s->f1 + p->g * uc;
    s->f2 = p->p * s->f2 + p->g * y;
}

size_t mrac_f64_run(const mrac_f64_params *p, mrac_f64_state *s, double phi, double gam,
                    double load, double y0, const double *r, size_t n, double bound, double *y,
                    double *u, double *ym, double *theta1, double *theta2, double *clamps)
{
    double yk = y0, e;
    for (size_t k = 0; k < n; ++k) {
        y[k] = yk;
        mrac_f64_step(p, s, r[k], yk, &u[k], &e, &ym[k]);
        theta1[k] = s->theta1;
        theta2[k] = s->theta2;
        if (clamps)
            clamps[k] = (double)s->clamps;
        /* nan compares false: a non-finite y or u is beyond any bound (a nan bound: no check) */
        if (bound == bound && !(fabs(yk) <= bound && fabs(u[k]) <= bound))
            return k + 1;
        yk = phi * yk + gam * (u[k] + load);
    }
    return n;
}

double mrac_f64_loop(const mrac_f64_params *p, mrac_f64_state *s, double phi, double gam,
                     double load, double y0, const double *r, size_t n, double *y, double *u,
                     double *ym, double *theta1, double *theta2)
{
    size_t m = mrac_f64_run(p, s, phi, gam, load, y0, r, n, NAN, y, u, ym, theta1, theta2, NULL);
    return m ? phi * y[m - 1] + gam * (u[m - 1] + load) : y0;
}
