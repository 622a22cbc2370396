/* The tracking precompensator (docs/precomp.md "Tracking on the 68HC11") on the emulated 68HC11 of
   hc11.h: same CPU, RAM, 3-byte 8.8 sign-magnitude numbers, SBRMULT, IDIV/FDIV, SBRADIN, SBRCorr,
   SBRDAOUT; new routines SBRSUMA, SBRRADIN, SBRFILT, SBRADAPTT, SBROPER, SBRINV. Centred model
   y - y0 = b (x - x0), fixed pole a (no pole adaptation), m = 4 (SBRCorr). */
enum {
    HC11T_X = 0x20, HC11T_X0 = 0x23, HC11T_Y0 = 0x26, HC11T_DX = 0x29, HC11T_RR = 0x2C,
    HC11T_RPREV = 0x2E, HC11T_YHAT = 0x3B, HC11T_ERR = 0x3E, HC11T_APOLE = 0x43,
    HC11T_A1 = 0x46, HC11T_KINV = 0x49, HC11T_LAM = 0x4C, HC11T_LAM1 = 0x4F, HC11T_PMIN = 0x52,
    HC11T_PMAX = 0x54, HC11T_T1 = 0x56
};

typedef struct {
    hc11_state cpu;              /* RAM, registers, hc11_counters */
    long add_sat;                /* SBRSUMA saturated a same-sign sum to $FFFF */
    long rf_neg;                 /* rf1 < 0: the D/A got 0 */
    uint8_t adr2;                /* A/D word of r_{t+m} (AN1) */
    /* E-cycles of the last sample, per routine (each with the caller's JSR) */
    long cyc_adin, cyc_filt, cyc_adapta, cyc_oper, cyc_inv, cyc_corr, cyc_daout, cyc_isr;
} hc11t_state;

/* Constants into RAM: gamma = $80:gamma_mag, ParB, PMin, PMax, a, 1 - a = $0100 - a, KInv
   (1/(1 - a), 8.8), lam, 1 - lam. Delay line, x, x0, y0, rprev = 0. adc_conv_cycles and
   isr_entry_cycles of t->cpu are kept (0: hc11_init's defaults). */
void hc11t_init(hc11t_state *t, uint16_t gamma_mag, uint16_t parb0, uint16_t pmin, uint16_t pmax,
                uint16_t a_mag, uint16_t kinv_mag, uint16_t lam_mag);

/* One TOC1 interrupt: SBRADIN (y, AN0), yy = EAD, SBRRADIN (r_{t+m}, AN1), SBRFILT, SBRADAPTT,
   SBROPER, SBRINV, SDA = max(rf1, 0), SBRCorr, SBRDAOUT. Returns the E-cycles. */
long hc11t_step(hc11t_state *t, uint8_t adr1, uint8_t adr2);

long hc11t_sbrsuma(hc11t_state *t);  /* SalMult = AA + BB, sign-magnitude */
long hc11t_sbrradin(hc11t_state *t, uint8_t adr2);
long hc11t_sbrfilt(hc11t_state *t);
long hc11t_sbradapta(hc11t_state *t);
long hc11t_sbroper(hc11t_state *t);
long hc11t_sbrinv(hc11t_state *t);
