/* The paper's C31 listings (Figs. 7, 9a, 9b), one C statement per instruction, on emulated
   registers. Cycle model: every instruction of the listings is single-cycle on the C3x (one H1
   cycle = two CLKIN periods), plus `prog_wait` per fetch and `data_wait` per data operand;
   pipeline conflicts do not occur in this code (direct addressing only, no ARn writes).
   docs/kernels.md has the instruction table. */
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include "cdefs/c31_float.h"
#include "cdefs/c31_mrac.h"

#define LOW32 0xFFFFFFFFull

static void tick(c31_mrac *m, int mem)
{
    m->instructions += 1;
    m->mem_accesses += mem;
    m->cycles += 1 + m->prog_wait + (long)mem * m->data_wait;
}

static void count_flags(c31_mrac *m, unsigned f)
{
    if (f & C31_FLAG_V) ++m->n_overflow;
    if (f & C31_FLAG_UF) ++m->n_underflow;
}

static int32_t ival(const c31_mrac *m, int r) { return (int32_t)(uint32_t)(m->r[r] & LOW32); }
static void iset(c31_mrac *m, int r, int32_t v)
{
    m->r[r] = (m->r[r] & ~LOW32) | (uint32_t)v; /* integer writes keep bits 39-32 */
}

/* LDP: data-page pointer, immediate */
static void ldp(c31_mrac *m) { tick(m, 0); }
/* LDF @mem, Rn */
static void ldf(c31_mrac *m, uint32_t w, int d) { m->r[d] = c31_x_from_f32(w); tick(m, 1); }
/* STF Rn, @mem: upper 32 bits of the register (drops 8 mantissa LSBs) */
static void stf(c31_mrac *m, int s, uint32_t *w) { *w = c31_f32_from_x(m->r[s]); tick(m, 1); }
/* MPYF @mem, Rn / MPYF Rs, Rd: Rd = Rd * src */
static void mpyf_m(c31_mrac *m, uint32_t w, int d)
{
    unsigned f = 0;
    m->r[d] = c31_mpyf(m->r[d], c31_x_from_f32(w), &f);
    count_flags(m, f);
    tick(m, 1);
}
static void mpyf_r(c31_mrac *m, int s, int d)
{
    unsigned f = 0;
    m->r[d] = c31_mpyf(m->r[d], m->r[s], &f);
    count_flags(m, f);
    tick(m, 0);
}
/* ADDF @mem, Rn / ADDF Rs, Rd: Rd = Rd + src */
static void addf_m(c31_mrac *m, uint32_t w, int d)
{
    unsigned f = 0;
    m->r[d] = c31_addf(m->r[d], c31_x_from_f32(w), &f);
    count_flags(m, f);
    tick(m, 1);
}
static void addf_r(c31_mrac *m, int s, int d)
{
    unsigned f = 0;
    m->r[d] = c31_addf(m->r[d], m->r[s], &f);
    count_flags(m, f);
    tick(m, 0);
}
/* SUBF Rs, Rd: Rd = Rd - Rs */
static void subf_r(c31_mrac *m, int s, int d)
{
    unsigned f = 0;
    m->r[d] = c31_subf(m->r[d], m->r[s], &f);
    count_flags(m, f);
    tick(m, 0);
}
/* NEGF Rs, Rd */
static void negf_r(c31_mrac *m, int s, int d)
{
    unsigned f = 0;
    m->r[d] = c31_negf(m->r[s], &f);
    count_flags(m, f);
    tick(m, 0);
}
/* FIX Rs, Rd (integer into the low 32 bits) */
static void fix_r(c31_mrac *m, int s, int d)
{
    unsigned f = 0;
    iset(m, d, c31_fix(m->r[s], &f));
    if (f & C31_FLAG_V) ++m->n_fix_sat;
    tick(m, 0);
}
/* FLOAT Rs, Rd */
static void float_r(c31_mrac *m, int s, int d) { m->r[d] = c31_float(ival(m, s)); tick(m, 0); }
/* LDI @mem, Rn / STI Rn, @mem / SUBI @mem, Rn (Rn = Rn - mem, two's complement wrap) */
static void ldi(c31_mrac *m, int32_t v, int d) { iset(m, d, v); tick(m, 1); }
static void sti(c31_mrac *m, int s, int32_t *v) { *v = ival(m, s); tick(m, 1); }
static void subi(c31_mrac *m, int32_t v, int d)
{
    iset(m, d, (int32_t)((uint32_t)ival(m, d) - (uint32_t)v));
    tick(m, 1);
}

/* Fig. 7a: reference model, eq. 20: sal_ant = const2 sal_ant + const1 ent; sal_act = fix */
static void fig7(c31_mrac *m)
{
    ldp(m);                        /* ldp  @const1        */
    ldf(m, m->const1, 5);          /* ldf  @const1, r5    */
    ldf(m, m->const2, 2);          /* ldf  @const2, r2    */
    mpyf_m(m, m->ent, 5);          /* mpyf @ent, r5       */
    mpyf_m(m, m->sal_ant, 2);      /* mpyf @sal_ant, r2   */
    addf_r(m, 5, 2);               /* addf r5, r2         */
    stf(m, 2, &m->sal_ant);        /* stf  r2, @sal_ant   */
    fix_r(m, 2, 3);                /* fix  r2, r3         */
    sti(m, 3, &m->sal_act);        /* sti  r3, @sal_act   */
}

/* Fig. 9a: plant output, error, FTam2 (eq. 22) and theta2 (eq. 26 with the + sign) */
static void fig9a(c31_mrac *m, int32_t s0_rdata)
{
    ldi(m, s0_rdata, 3);           /* ldi  @S0_rdata, R3        */
    float_r(m, 3, 2);              /* float r3, r2              */
    mpyf_m(m, m->adc_scale, 2);    /* mpyf 0.0000154958, r2 (held in memory, see docs) */
    fix_r(m, 2, 3);                /* fix  r2, r3               */
    sti(m, 3, &m->sal_real);       /* sti  r3, @sal_real        */
    ldi(m, m->sal_real, 7);        /* ldi  @sal_real, r7        */
    float_r(m, 7, 1);              /* float r7, r1              */
    subi(m, m->sal_act, 7);        /* subi @sal_act, r7         */
    float_r(m, 7, 6);              /* float r7, r6              */
    stf(m, 6, &m->error);          /* stf  r6, @error           */
    ldf(m, m->cam1, 5);            /* ldf  @cam1, r5            */
    ldf(m, m->cam2, 2);            /* ldf  @cam2, r2            */
    mpyf_r(m, 1, 5);               /* mpyf r1, r5               */
    mpyf_m(m, m->amant, 2);        /* mpyf @amant, r2           */
    addf_r(m, 5, 2);               /* addf r5, r2               */
    stf(m, 2, &m->amant);          /* stf  r2, @amant           */
    mpyf_m(m, m->error, 2);        /* mpyf @error, r2           */
    mpyf_m(m, m->gama, 2);         /* mpyf @gama, r2            */
    addf_m(m, m->teta2ant, 2);     /* addf @teta2ant, r2        */
    stf(m, 2, &m->teta2ant);       /* stf  r2, @teta2ant        */
}

/* Fig. 9b: FTam1 (eq. 21), theta1 (eq. 25) and u = theta1 ent - theta2 y (eq. 9) */
static void fig9b(c31_mrac *m)
{
    ldf(m, m->cam1, 5);            /* ldf  @cam1, r5            */
    ldf(m, m->cam2, 2);            /* ldf  @cam2, r2            */
    mpyf_m(m, m->ent, 5);          /* mpyf @ent, r5             */
    mpyf_m(m, m->bamant, 2);       /* mpyf @bamant, r2          */
    addf_r(m, 5, 2);               /* addf r5, r2               */
    stf(m, 2, &m->bamant);         /* stf  r2, @bamant          */
    mpyf_m(m, m->error, 2);        /* mpyf @error, r2           */
    mpyf_m(m, m->gama, 2);         /* mpyf @gama, r2            */
    negf_r(m, 2, 2);               /* negf r2, r2               */
    addf_m(m, m->teta1ant, 2);     /* addf @teta1ant, r2        */
    stf(m, 2, &m->teta1ant);       /* stf  r2, @teta1ant        */
    mpyf_m(m, m->ent, 2);          /* mpyf @ent, r2             */
    mpyf_m(m, m->teta2ant, 1);     /* mpyf @teta2ant, r1        */
    subf_r(m, 1, 2);               /* subf r1, r2               */
    fix_r(m, 2, 3);                /* fix  r2, r3               */
    sti(m, 3, &m->u);              /* sti  r3, @u               */
}

long c31_mrac_step(c31_mrac *m, int32_t s0_rdata)
{
    m->cycles = m->overhead;
    m->instructions = 0;
    m->mem_accesses = 0;
    if (m->model_first) fig7(m);
    fig9a(m, s0_rdata);
    fig9b(m);
    if (!m->model_first) fig7(m);
    ++m->steps;
    return m->cycles;
}

double c31_mrac_loop(c31_mrac *m, double phi, double gam, double load, double y0,
                     double u_scale, double adc_gain, const uint32_t *ent_words, size_t n,
                     double *y, int32_t *u, int32_t *ym, double *theta1, double *theta2)
{
    double yk = y0;
    for (size_t k = 0; k < n; ++k) {
        double w = nearbyint(yk * adc_gain); /* the ADC word, saturated like a converter */
        int32_t adc = w >= 2147483647.0 ? INT32_MAX : w <= -2147483648.0 ? INT32_MIN : (int32_t)w;
        y[k] = yk;
        m->ent = ent_words[k];
        c31_mrac_step(m, adc);
        u[k] = m->u;
        ym[k] = m->sal_act;
        theta1[k] = c31_f32_to_double(m->teta1ant);
        theta2[k] = c31_f32_to_double(m->teta2ant);
        yk = phi * yk + gam * ((double)m->u * u_scale + load);
    }
    return yk;
}

/* What simulate's step-by-step loop does around the listing (services/algorithms/chips/c31_mrac.py,
   services/offline/simulate.py), in the same IEEE double operations and order: ent is the single
   word of r * units_per_volt rounded to nearest; the ADC word round-half-even(y * units_per_volt /
   adc_scale) saturated to int32 (adc_sat: the word is at an int32 bound); the plant integrates
   u = u_int / units_per_volt. Stops after the first tick whose y or u is beyond [-bound, bound] or
   non-finite (a nan bound never stops), and before a tick whose ADC or reference value is not
   finite (*bad = 1: the step-by-step loop raises there). Returns the ticks written. */
size_t c31_mrac_run(c31_mrac *m, double phi, double gam, double load, double y0,
                    double units_per_volt, double adc_scale, const double *r, size_t n,
                    double bound, double *y, long *u, long *ym, double *error,
                    double *theta1, double *theta2, long *cycles, long *overflows,
                    long *underflows, long *fix_sats, long *adc_sat, int *bad)
{
    double yk = y0;
    *bad = 0;
    for (size_t k = 0; k < n; ++k) {
        double ent = r[k] * units_per_volt;
        double w = nearbyint(yk * units_per_volt / adc_scale);
        unsigned f = 0;
        int32_t adc;
        double uk;
        if (!isfinite(ent) || !isfinite(w)) {
            *bad = 1;
            return k;
        }
        adc = w >= 2147483647.0 ? INT32_MAX : w <= -2147483648.0 ? INT32_MIN : (int32_t)w;
        m->ent = c31_f32_from_double(ent, C31_ROUND_NEAREST, &f);
        y[k] = yk;
        cycles[k] = c31_mrac_step(m, adc);
        u[k] = m->u;
        ym[k] = m->sal_act;
        error[k] = c31_f32_to_double(m->error);
        theta1[k] = c31_f32_to_double(m->teta1ant);
        theta2[k] = c31_f32_to_double(m->teta2ant);
        overflows[k] = m->n_overflow;
        underflows[k] = m->n_underflow;
        fix_sats[k] = m->n_fix_sat;
        adc_sat[k] = adc == INT32_MAX || adc == INT32_MIN;
        uk = (double)m->u / units_per_volt;
        if (bound == bound && !(fabs(yk) <= bound && fabs(uk) <= bound))
            return k + 1;
        yk = phi * yk + gam * (uk + load);
    }
    return n;
}
