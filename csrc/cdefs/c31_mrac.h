/* The paper's TMS320C31 MIT-rule MRAC (Figs. 7, 9a, 9b) run instruction by instruction on
   emulated registers. Memory words hold what the DSP's data memory holds: single-precision
   floats (uint32_t C3x words) and 32-bit integers. The caller owns the struct, fills the
   constants once (assembled .float values) and may change `ent` (the reference) between steps. */
typedef struct {
    /* data memory: constants */
    uint32_t ent, const1, const2, cam1, cam2, gama, adc_scale;
    /* data memory: variables (sal_ant, amant, bamant, error, teta*ant are floats) */
    uint32_t sal_ant, amant, bamant, error, teta1ant, teta2ant;
    int32_t sal_act, sal_real, u;
    /* registers R0..R7: 40-bit extended words; integer instructions use the low 32 bits */
    uint64_t r[8];
    /* configuration */
    int model_first;   /* 1: Fig. 7 runs before Fig. 9 in the sample (default), 0: after */
    int data_wait;     /* wait states per data-memory operand access */
    int prog_wait;     /* wait states per instruction fetch */
    int overhead;      /* cycles per sample outside the listings (ISR entry, context save) */
    /* results of the last step and running counters */
    long cycles, instructions, mem_accesses;
    long n_overflow, n_underflow, n_fix_sat, steps;
} c31_mrac;

/* One sample: reads s0_rdata (the serial-port ADC word), writes m->u. Returns the cycles. */
long c31_mrac_step(c31_mrac *m, int32_t s0_rdata);

/* Closed loop with a sampled first-order plant y+ = phi y + gam (u * u_scale + load), the ADC
   word round(y * adc_gain) saturated to int32, n samples; ent_words[k] is the reference word of
   tick k. Writes y, u, ym (sal_act), theta1, theta2 (as doubles) per tick; returns the final y. */
double c31_mrac_loop(c31_mrac *m, double phi, double gam, double load, double y0,
                     double u_scale, double adc_gain, const uint32_t *ent_words, size_t n,
                     double *y, int32_t *u, int32_t *ym, double *theta1, double *theta2);

/* simulate's loop on the first-order plant, as the step path runs it (units_per_volt, the ADC
   word round(y * units_per_volt / adc_scale), u = u_int / units_per_volt), with per-tick outputs
   into caller-owned arrays [n]: y, u (u_int), ym (sal_act), error, theta1, theta2 (values of the
   single words), cycles, the running overflow / underflow / FIX-saturation counts, adc_sat (0/1).
   Stops after the first tick with y or u beyond [-bound, bound] or non-finite (nan bound: never),
   or before a tick whose reference or ADC value is not finite (*bad = 1). Returns ticks written. */
size_t c31_mrac_run(c31_mrac *m, double phi, double gam, double load, double y0,
                    double units_per_volt, double adc_scale, const double *r, size_t n,
                    double bound, double *y, long *u, long *ym, double *error,
                    double *theta1, double *theta2, long *cycles, long *overflows,
                    long *underflows, long *fix_sats, long *adc_sat, int *bad);
