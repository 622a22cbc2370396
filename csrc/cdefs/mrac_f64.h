/* float64 MIT-rule MRAC: the same operations, in the same order, as services/controller/mrac.py. */
typedef struct {
    double ts, gamma, alpha, p, km, g;
    int normalized;
    double th1_lo, th1_hi, th2_lo, th2_hi;
} mrac_f64_params;

typedef struct {
    double theta1, theta2, ym, f1, f2;
    long clamps;
} mrac_f64_state;

/* One sample: updates *s, writes u, e and the model output of this tick. */
void mrac_f64_step(const mrac_f64_params *p, mrac_f64_state *s, double uc, double y,
                   double *u, double *e, double *ym);

/* Closed loop of the LTI first-order plant y+ = phi y + gam (u + load) and the MRAC, n samples.
   r[n] in; y, u, ym, theta1, theta2 [n] out (values at each tick). Returns the final plant y. */
double mrac_f64_loop(const mrac_f64_params *p, mrac_f64_state *s, double phi, double gam,
                     double load, double y0, const double *r, size_t n, double *y, double *u,
                     double *ym, double *theta1, double *theta2);

/* The same loop, stopping at the first tick whose y or u is non-finite or beyond [-bound, bound]
   (that tick written; a nan bound never stops). clamps[n] out (may be NULL): the state's clamp
   count after each tick. Returns the ticks written: n, or the stopping tick + 1. */
size_t mrac_f64_run(const mrac_f64_params *p, mrac_f64_state *s, double phi, double gam,
                    double load, double y0, const double *r, size_t n, double bound, double *y,
                    double *u, double *ym, double *theta1, double *theta2, double *clamps);
