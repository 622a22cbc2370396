/* The thesis's 68HC11 program (Appendix A), routine by routine, one call per instruction.
   Each helper executes one instruction on the emulated CPU and adds its E-cycles (M68HC11
   Reference Manual, Appendix A / MC68HC11A8 Technical Data Table 10-1; docs/kernels.md).
   OCR repairs (labels, mnemonics, gamma) are marked "OCR:" and listed in docs/kernels.md. */
#include <stddef.h>
#include <stdint.h>
#include "cdefs/hc11.h"
#include "cdefs/hc11_tracking.h"

/* E-cycles by instruction and addressing mode, as used by this program */
enum {
    T_LDAA_IMM = 2, T_LDAA_DIR = 3, T_LDAA_EXT = 4, T_LDAA_INDX = 4,
    T_STAA_DIR = 3, T_STAA_EXT = 4, T_STAA_INDY = 5,
    T_LDD_IMM = 3, T_LDD_DIR = 4, T_LDD_EXT = 5, T_LDD_INDX = 5,
    T_STD_DIR = 4, T_STD_EXT = 5, T_STD_INDY = 6,
    T_LDX_IMM = 3, T_LDX_DIR = 4, T_LDY_IMM = 4,
    T_ADDD_IMM = 4, T_ADDD_DIR = 5, T_SUBD_DIR = 5, T_CPD_IMM = 5, T_CPD_DIR = 6,
    T_CMPA_IMM = 2, T_EORA_IMM = 2, T_EORA_DIR = 3, T_ANDA_IMM = 2, T_INC_EXT = 6,
    T_MUL = 10, T_IDIV = 41, T_FDIV = 41, T_XGDX = 3, T_PSH = 3, T_PUL = 4,
    T_DEX = 3, T_DEY = 4, T_CLC = 2, T_BRANCH = 3, T_JSR_EXT = 6, T_RTS = 5, T_RTI = 12,
    T_JMP_EXT = 3, T_IRQ = 12
};

static uint16_t dreg(const hc11_state *s) { return (uint16_t)((s->a << 8) | s->b); }
static void setd(hc11_state *s, uint16_t d) { s->a = (uint8_t)(d >> 8); s->b = (uint8_t)d; }
static void nz8(hc11_state *s, uint8_t v) { s->n = (v & 0x80) != 0; s->z = v == 0; }
static void nz16(hc11_state *s, uint16_t v) { s->n = (v & 0x8000) != 0; s->z = v == 0; }
static void cyc(hc11_state *s, int n) { s->cnt.cycles += n; }
static uint16_t rd16(const hc11_state *s, int a)
{
    return (uint16_t)((s->ram[a & 0xFF] << 8) | s->ram[(a + 1) & 0xFF]);
}
static void wr16(hc11_state *s, int a, uint16_t v)
{
    s->ram[a & 0xFF] = (uint8_t)(v >> 8);
    s->ram[(a + 1) & 0xFF] = (uint8_t)v;
}

/* loads and stores (N, Z from the value) */
static void ldaa_imm(hc11_state *s, uint8_t v) { s->a = v; nz8(s, v); cyc(s, T_LDAA_IMM); }
static void ldab_imm(hc11_state *s, uint8_t v) { s->b = v; nz8(s, v); cyc(s, T_LDAA_IMM); }
static void ldaa_dir(hc11_state *s, int a) { s->a = s->ram[a]; nz8(s, s->a); cyc(s, T_LDAA_DIR); }
static void ldab_dir(hc11_state *s, int a) { s->b = s->ram[a]; nz8(s, s->b); cyc(s, T_LDAA_DIR); }
static void staa_dir(hc11_state *s, int a) { s->ram[a] = s->a; nz8(s, s->a); cyc(s, T_STAA_DIR); }
static void stab_dir(hc11_state *s, int a) { s->ram[a] = s->b; nz8(s, s->b); cyc(s, T_STAA_DIR); }
static void ldd_imm(hc11_state *s, uint16_t v) { setd(s, v); nz16(s, v); cyc(s, T_LDD_IMM); }
static void ldd_dir(hc11_state *s, int a) { ldd_imm(s, rd16(s, a)); cyc(s, T_LDD_DIR - T_LDD_IMM); }
static void std_dir(hc11_state *s, int a) { wr16(s, a, dreg(s)); nz16(s, dreg(s)); cyc(s, T_STD_DIR); }
static void ldx_imm(hc11_state *s, uint16_t v) { s->x = v; nz16(s, v); cyc(s, T_LDX_IMM); }
static void ldx_dir(hc11_state *s, int a) { ldx_imm(s, rd16(s, a)); cyc(s, T_LDX_DIR - T_LDX_IMM); }

/* arithmetic: C is the carry (add) or borrow (subtract/compare) */
static void addd_val(hc11_state *s, uint16_t m, int t)
{
    uint32_t r = (uint32_t)dreg(s) + m;
    s->c = r > 0xFFFF;
    setd(s, (uint16_t)r);
    nz16(s, (uint16_t)r);
    cyc(s, t);
}
static void subd_val(hc11_state *s, uint16_t m, int t)
{
    uint16_t d = dreg(s);
    s->c = m > d;
    setd(s, (uint16_t)(d - m));
    nz16(s, dreg(s));
    cyc(s, t);
}
static void cpd_val(hc11_state *s, uint16_t m, int t)
{
    uint16_t d = dreg(s);
    s->c = m > d;
    nz16(s, (uint16_t)(d - m));
    cyc(s, t);
}
static void cmpa_imm(hc11_state *s, uint8_t m)
{
    s->c = m > s->a;
    nz8(s, (uint8_t)(s->a - m));
    cyc(s, T_CMPA_IMM);
}
static void eora_dir(hc11_state *s, int a) { s->a ^= s->ram[a]; nz8(s, s->a); cyc(s, T_EORA_DIR); }
static void mul(hc11_state *s) { setd(s, (uint16_t)(s->a * s->b)); s->c = (s->b & 0x80) != 0; cyc(s, T_MUL); }
static void xgdx(hc11_state *s) { uint16_t t = dreg(s); setd(s, s->x); s->x = t; cyc(s, T_XGDX); }
static void psha(hc11_state *s) { s->stack[s->sp++ & 31] = s->a; cyc(s, T_PSH); }
static void pshb(hc11_state *s) { s->stack[s->sp++ & 31] = s->b; cyc(s, T_PSH); }
static void pula(hc11_state *s) { s->a = s->stack[--s->sp & 31]; cyc(s, T_PUL); }
static void pulb(hc11_state *s) { s->b = s->stack[--s->sp & 31]; cyc(s, T_PUL); }
static int br(hc11_state *s, int taken) { cyc(s, T_BRANCH); return taken; }
static void jsr(hc11_state *s) { cyc(s, T_JSR_EXT); }
static void rts(hc11_state *s) { cyc(s, T_RTS); }

uint16_t hc11_idiv(uint16_t d, uint16_t x, uint16_t *rem, int *carry)
{
    *carry = x == 0;
    if (x == 0) { *rem = d; return 0xFFFF; }
    *rem = (uint16_t)(d % x);
    return (uint16_t)(d / x);
}

uint16_t hc11_fdiv(uint16_t d, uint16_t x, uint16_t *rem, int *overflow, int *carry)
{
    *carry = x == 0;
    *overflow = x <= d;
    if (x <= d) { *rem = d; return 0xFFFF; }
    uint32_t n = (uint32_t)d << 16;
    *rem = (uint16_t)(n % x);
    return (uint16_t)(n / x);
}

static void idiv(hc11_state *s)
{
    uint16_t r;
    int c;
    if (s->x == 0) ++s->cnt.div_zero;
    uint16_t q = hc11_idiv(dreg(s), s->x, &r, &c);
    s->x = q;
    setd(s, r);
    s->c = (uint8_t)c;
    s->z = q == 0;
    cyc(s, T_IDIV);
}

static void fdiv(hc11_state *s)
{
    uint16_t r;
    int v, c;
    if (s->x == 0) ++s->cnt.div_zero;
    uint16_t q = hc11_fdiv(dreg(s), s->x, &r, &v, &c);
    if (v) ++s->cnt.fdiv_ovf;
    s->x = q;
    setd(s, r);
    s->c = (uint8_t)c;
    s->z = q == 0;
    cyc(s, T_FDIV);
}

uint32_t hc11_get3(const hc11_state *s, int a)
{
    return ((uint32_t)s->ram[a & 0xFF] << 16) | rd16(s, a + 1);
}
void hc11_put3(hc11_state *s, int a, uint32_t v)
{
    s->ram[a & 0xFF] = (uint8_t)(v >> 16);
    wr16(s, a + 1, (uint16_t)v);
}
uint16_t hc11_get16(const hc11_state *s, int a) { return rd16(s, a); }
void hc11_put16(hc11_state *s, int a, uint16_t v) { wr16(s, a, v); }

/* SBRMULT: SalMult = AA * BB from four byte products (MUL), saturating to $FFFF. */
long hc11_sbrmult(hc11_state *s)
{
    long c0 = s->cnt.cycles;
    const int AA = HC11_AA, BB = HC11_BB, SM = HC11_SALMULT;
    int sat = 0;
    /* AH * BH: its high byte must be 0; its low byte is the result's high byte */
    ldaa_dir(s, AA + 1);
    if (br(s, s->z)) goto zero;
    ldab_dir(s, BB + 1);
    if (br(s, s->z)) goto zero;
    mul(s);
    cmpa_imm(s, 0x00);
    if (br(s, !s->z)) { sat = 1; goto satura; }
    pshb(s);
    (void)br(s, 1); /* bra SIGUE */
    goto sigue;
zero:
    ldab_imm(s, 0x00); /* OCR: 1dab */
    pshb(s);
sigue: /* AL * BL: keep its high byte */
    ldaa_dir(s, AA + 2);
    if (br(s, s->z)) goto zero1;
    ldab_dir(s, BB + 2);
    if (br(s, s->z)) goto zero1;
    mul(s);
    psha(s);
    (void)br(s, 1);
    goto sigue1;
zero1:
    ldaa_imm(s, 0x00);
    psha(s);
sigue1: /* AL * BH */
    ldaa_dir(s, AA + 2);
    if (br(s, s->z)) goto zero2;
    ldab_dir(s, BB + 1);
    if (br(s, s->z)) goto zero2;
    mul(s);
    pshb(s);
    psha(s);
    (void)br(s, 1);
    goto sigue2;
zero2:
    ldd_imm(s, 0x0000);
    pshb(s);
    psha(s);
sigue2: /* AH * BL */
    ldaa_dir(s, AA + 1);
    if (br(s, s->z)) goto zero3;
    ldab_dir(s, BB + 2);
    if (br(s, s->z)) goto zero3;
    mul(s);
    std_dir(s, SM + 1);
    (void)br(s, 1);
    goto sigue3;
zero3:
    ldd_imm(s, 0x0000);
    std_dir(s, SM + 1);
sigue3: /* sums of the partial products */
    pula(s);
    pulb(s);
    addd_val(s, rd16(s, SM + 1), T_ADDD_DIR); /* OCR: add */
    if (br(s, s->c)) {
        /* unreachable: AH*BH < 256 bounds AL*BH + AH*BL by 255*256; the chip would also leave
           two bytes on its stack here */
        s->sp -= 2;
        sat = 1;
        goto satura;
    }
    std_dir(s, SM + 1);
    pulb(s);
    pula(s);
    addd_val(s, rd16(s, SM + 1), T_ADDD_DIR);
    if (br(s, !s->c)) goto fin;
    sat = 1;
satura:
    ldd_imm(s, 0xFFFF);
fin:
    std_dir(s, SM + 1);
    ldaa_dir(s, AA); /* sign = xor of the sign bytes */
    eora_dir(s, BB);
    staa_dir(s, SM);
    rts(s);
    if (sat) ++s->cnt.mult_sat;
    return s->cnt.cycles - c0;
}

static void call_mult(hc11_state *s) { jsr(s); hc11_sbrmult(s); }

/* One IDIV + FDIV quotient of D by X in 8.8 into ram[dst+1..dst+2]; returns 1 when the IDIV
   quotient did not fit a byte (the caller's saturation path). */
static int div88(hc11_state *s, int dst)
{
    idiv(s);
    xgdx(s);
    cmpa_imm(s, 0x00);
    if (br(s, !s->z)) { ++s->cnt.div_sat; return 1; }
    stab_dir(s, dst + 1);
    xgdx(s);
    return 0;
}

/* SBRBINV: the square reference (3 or 4, toggling every $0100 samples) divided by ParB. */
long hc11_sbrbinv(hc11_state *s)
{
    long c0 = s->cnt.cycles;
    const int RF1 = HC11_RF1;
    s->c = 0;
    cyc(s, T_CLC); /* OCR: "clic"; CLC or CLI, 2 cycles, no effect on the data */
    ldd_dir(s, HC11_CONT);
    addd_val(s, 0x0001, T_ADDD_IMM);
    std_dir(s, HC11_CONT);
    ldd_imm(s, HC11_HALF_PERIOD);
    cpd_val(s, rd16(s, HC11_CONT), T_CPD_DIR);
    if (!br(s, !s->z)) {
        ldd_imm(s, 0x0000);
        std_dir(s, HC11_CONT);
        ldaa_imm(s, 0x01);
        eora_dir(s, HC11_BAN);
        staa_dir(s, HC11_BAN);
    }
    ldaa_dir(s, HC11_BAN); /* Esc */
    cmpa_imm(s, 0x00);
    ldd_imm(s, br(s, !s->z) ? 0x0400 : 0x0300); /* bne Divide: 4, else 3 */
    ldx_dir(s, HC11_PARB);
    if (div88(s, RF1)) {
        /* OCR: the printed saturation stores into aux+1 and falls into Divide (3-branch) or
           loads memory $FFFF (4-branch); both are dead while ParB >= ParBMin. We saturate rf1. */
        ldd_imm(s, 0xFFFF);
        std_dir(s, RF1 + 1);
    } else {
        ldx_dir(s, HC11_PARB);
        fdiv(s);
        xgdx(s);
        staa_dir(s, RF1 + 2);
        (void)br(s, 1); /* bra FinBinv */
    }
    ldaa_imm(s, 0x00); /* FinBinv */
    staa_dir(s, RF1);
    rts(s);
    return s->cnt.cycles - c0;
}

/* SBRADAPTA from "SalMult = rfm^2" to ParB's step, instruction by instruction: with AUX =
 * gamma x e (sign in its first byte), ParB -/+= AUX/(1 + x^2) (the divide saturated at $FFFF). The
 * listing's own sequence; the tracking program runs it on its regressor dx (x = HC11T_DX). */
static void parb_step(hc11_state *s, int x)
{
    const int AA = HC11_AA, BB = HC11_BB, SM = HC11_SALMULT, AUX = HC11_AUX;
    ldd_dir(s, x + 1);    /* SalMult = x^2 */
    std_dir(s, AA + 1);
    std_dir(s, BB + 1);
    ldaa_imm(s, 0x00);
    staa_dir(s, AA);
    staa_dir(s, BB);
    call_mult(s);
    /* inc SalMult+1: 1 + x^2 on the integer byte, no carry into anything */
    if (s->ram[SM + 1] == 0xFF) ++s->cnt.inc_wrap;
    s->ram[SM + 1] = (uint8_t)(s->ram[SM + 1] + 1);
    nz8(s, s->ram[SM + 1]);
    cyc(s, T_INC_EXT);
    ldd_dir(s, AUX + 1);
    ldx_dir(s, SM + 1);
    if (div88(s, AUX)) {  /* SatDiv */
        ldd_imm(s, 0xFFFF);
        std_dir(s, AUX + 1);
    } else {
        ldx_dir(s, SM + 1);
        fdiv(s);
        xgdx(s);
        staa_dir(s, AUX + 2);
        (void)br(s, 1);   /* bra Signo */
    }
    /* Signo (OCR: printed one line early, on std aux+1) */
    ldaa_dir(s, AUX);
    eora_dir(s, SM);
    staa_dir(s, AUX);
    cmpa_imm(s, 0x00);
    if (!br(s, s->z)) {   /* beq SUMA not taken: negative step */
        ldd_dir(s, HC11_PARB);
        subd_val(s, rd16(s, AUX + 1), T_SUBD_DIR);
        std_dir(s, HC11_PARB);
        (void)br(s, 1);   /* OCR: "SUMA: bra FinAdapta" - label one line early; bra to the clamps */
    } else {              /* SUMA */
        ldd_dir(s, HC11_PARB);
        addd_val(s, rd16(s, AUX + 1), T_ADDD_DIR);
        std_dir(s, HC11_PARB);
    }
}

/* SBRADAPTA: b(t+1) = b(t) + gamma rfm (yy - rfm b)/(1 + rfm^2), clamped to ParBMin/ParBMax. */
long hc11_sbradapta(hc11_state *s)
{
    long c0 = s->cnt.cycles;
    const int AA = HC11_AA, BB = HC11_BB, SM = HC11_SALMULT, AUX = HC11_AUX, RFM = HC11_RFM;
    ldd_dir(s, RFM + 1);
    std_dir(s, AA + 1);
    ldd_dir(s, HC11_PARB);
    std_dir(s, BB + 1);
    ldaa_imm(s, 0x00);
    staa_dir(s, AA);
    staa_dir(s, BB); /* OCR: the label ResyMul printed here belongs below */
    call_mult(s);    /* SalMult = rfm b */
    ldd_dir(s, HC11_YY);
    cpd_val(s, rd16(s, SM + 1), T_CPD_DIR);
    if (!br(s, s->c || s->z)) { /* bls ResyMul (OCR: bis); yy > rfm b: aux = -(yy - rfm b) */
        subd_val(s, rd16(s, SM + 1), T_SUBD_DIR);
        std_dir(s, AUX + 1);
        ldaa_imm(s, 0x80);
        staa_dir(s, AUX);
        (void)br(s, 1); /* bra OtraMu */
    } else {            /* ResyMul: aux = +(rfm b - yy) */
        ldd_dir(s, SM + 1);
        subd_val(s, rd16(s, HC11_YY), T_SUBD_DIR);
        std_dir(s, AUX + 1);
        ldaa_imm(s, 0x00);
        staa_dir(s, AUX);
    }
    /* OtraMu (label lost in the OCR): SalMult = rfm aux */
    ldd_dir(s, RFM + 1);
    std_dir(s, AA + 1);
    ldaa_dir(s, RFM);
    staa_dir(s, AA);
    ldd_dir(s, AUX);
    std_dir(s, BB);
    ldaa_dir(s, AUX + 2);
    staa_dir(s, BB + 2); /* OCR: std BB+2 (would also write BB+3 = SalMult, rewritten next) */
    call_mult(s);
    ldd_dir(s, SM);       /* AA = SalMult */
    std_dir(s, AA);
    ldaa_dir(s, SM + 2);
    staa_dir(s, AA + 2);
    ldd_dir(s, HC11_GAMMA);
    std_dir(s, BB);
    ldaa_dir(s, HC11_GAMMA + 2);
    staa_dir(s, BB + 2);
    call_mult(s);         /* SalMult = gamma rfm aux */
    ldd_dir(s, SM);
    std_dir(s, AUX);
    ldaa_dir(s, SM + 2);
    staa_dir(s, AUX + 2);
    parb_step(s, RFM);
    cpd_val(s, HC11_PARBMIN, T_CPD_IMM);
    if (!br(s, !s->n)) {  /* bpl (OCR: to FinAdapt, which would skip the max check) */
        ++s->cnt.clamp_min;
        ldd_imm(s, HC11_PARBMIN);
        std_dir(s, HC11_PARB);
    }
    ldd_dir(s, HC11_PARB);
    cpd_val(s, HC11_PARBMAX, T_CPD_IMM);
    if (!br(s, s->n)) {   /* bmi FinAdapta */
        ++s->cnt.clamp_max;
        ldd_imm(s, HC11_PARBMAX);
        std_dir(s, HC11_PARB);
    }
    rts(s);
    return s->cnt.cycles - c0;
}

/* SBRCorr: copies rf4 -> rfm, rf3 -> rf4, rf2 -> rf3, rf1 -> rf2 with X and Y stepping down. */
long hc11_sbrcorr(hc11_state *s)
{
    long c0 = s->cnt.cycles;
    ldaa_imm(s, 0x00);
    staa_dir(s, 0x00); /* offset */
    ldx_imm(s, HC11_RF4);
    s->y = HC11_RFM;
    cyc(s, T_LDY_IMM); /* OCR: ldym */
    for (;;) {
        /* ldd offset,X; std offset,Y; ldaa offset+2,X; staa offset+2,Y (offset = $00) */
        setd(s, rd16(s, s->x)); nz16(s, dreg(s)); cyc(s, T_LDD_INDX);
        wr16(s, s->y, dreg(s)); cyc(s, T_STD_INDY);
        s->a = s->ram[(s->x + 2) & 0xFF]; cyc(s, T_LDAA_INDX);
        s->ram[(s->y + 2) & 0xFF] = s->a; cyc(s, T_STAA_INDY);
        s->y -= 3; cyc(s, 3 * T_DEY);
        --s->x; cyc(s, T_DEX);
        s->z = s->x == 0;
        if (br(s, s->z)) break; /* beq FinCorr */
        s->x -= 2; cyc(s, 2 * T_DEX);
        (void)br(s, 1);         /* bra OtroCorr */
    }
    rts(s);
    return s->cnt.cycles - c0;
}

/* SBRADIN: start a conversion, poll CCF, EAD = (ADR1:00) * $0013 (8.8). */
long hc11_sbradin(hc11_state *s, uint8_t adr1)
{
    long c0 = s->cnt.cycles;
    ldaa_imm(s, 0x20);
    cyc(s, T_STAA_EXT); /* staa ADCTL: starts the scan; OCR: the label espera belongs below */
    long t = 0;
    for (;;) {          /* espera: ldaa ADCTL; anda #$80; beq espera */
        t += T_LDAA_EXT;
        cyc(s, T_LDAA_EXT + T_ANDA_IMM + T_BRANCH);
        int ccf = t >= s->adc_conv_cycles;
        t += T_ANDA_IMM + T_BRANCH;
        if (ccf) break;
    }
    s->adr1 = adr1;
    s->a = adr1; cyc(s, T_LDAA_EXT); /* ldaa ADR1 (OCR: ADRL) */
    ldab_imm(s, 0x00);
    std_dir(s, HC11_AA + 1);
    ldd_imm(s, HC11_AD_FACTOR);
    std_dir(s, HC11_BB + 1);
    stab_dir(s, HC11_AA); /* stores B = $13 in both sign bytes: the product's sign is still + */
    stab_dir(s, HC11_BB);
    call_mult(s);
    ldd_dir(s, HC11_SALMULT + 1);
    std_dir(s, HC11_EAD);
    rts(s);
    return s->cnt.cycles - c0;
}

/* SBRDAOUT: PORTC = integer byte of SDA * $1840. */
long hc11_sbrdaout(hc11_state *s)
{
    long c0 = s->cnt.cycles;
    ldd_dir(s, HC11_SDA);
    std_dir(s, HC11_AA + 1);
    ldd_imm(s, HC11_DA_FACTOR);
    std_dir(s, HC11_BB + 1);
    ldaa_imm(s, 0x00);
    staa_dir(s, HC11_AA);
    staa_dir(s, HC11_BB);
    call_mult(s);
    ldaa_dir(s, HC11_SALMULT + 1);
    s->portc = s->a; cyc(s, T_STAA_EXT);
    rts(s);
    return s->cnt.cycles - c0;
}

void hc11_init(hc11_state *s)
{
    int conv = s->adc_conv_cycles, entry = s->isr_entry_cycles;
    hc11_state z = {0};
    *s = z;
    s->adc_conv_cycles = conv > 0 ? conv : 128;
    s->isr_entry_cycles = entry > 0 ? entry : T_IRQ + T_JMP_EXT;
    hc11_put3(s, HC11_GAMMA, 0x800019); /* OCR: magnitude printed $0000 beside "0.1" */
    wr16(s, HC11_PARB, 0x0100);
}

long hc11_step(hc11_state *s, uint8_t adr1)
{
    long c0 = s->cnt.cycles;
    cyc(s, s->isr_entry_cycles);
    /* SVTOC1: ldd TCNT; ldaa #$80; staa TFLG1; ldd TOC1; addd #Periodo; std TOC1 */
    cyc(s, T_LDD_EXT + T_LDAA_IMM + T_STAA_EXT + T_LDD_EXT + T_ADDD_IMM + T_STD_EXT);
    long c = s->cnt.cycles;
    jsr(s);
    hc11_sbradin(s, adr1);
    s->cyc_adin = s->cnt.cycles - c;
    ldd_dir(s, HC11_EAD);
    std_dir(s, HC11_YY);
    c = s->cnt.cycles;
    jsr(s);
    hc11_sbrbinv(s);
    s->cyc_binv = s->cnt.cycles - c;
    ldd_dir(s, HC11_RF1 + 1); /* OCR: rfi+1 */
    std_dir(s, HC11_SDA);
    c = s->cnt.cycles;
    jsr(s);
    hc11_sbradapta(s);
    s->cyc_adapta = s->cnt.cycles - c;
    c = s->cnt.cycles;
    jsr(s);
    hc11_sbrcorr(s);
    s->cyc_corr = s->cnt.cycles - c;
    c = s->cnt.cycles;
    jsr(s);
    hc11_sbrdaout(s);
    s->cyc_daout = s->cnt.cycles - c;
    /* the BUFFALO display of ParB and yy is left out: its time is the SCI's, not the CPU's */
    cyc(s, T_RTI);
    ++s->steps;
    s->cyc_isr = s->cnt.cycles - c0;
    return s->cyc_isr;
}

uint32_t hc11_mult(uint32_t a, uint32_t b, long *cycles, int *saturated)
{
    hc11_state s = {0};
    hc11_put3(&s, HC11_AA, a);
    hc11_put3(&s, HC11_BB, b);
    long c = hc11_sbrmult(&s);
    if (cycles) *cycles = c;
    if (saturated) *saturated = s.cnt.mult_sat != 0;
    return hc11_get3(&s, HC11_SALMULT);
}

void hc11_mult_batch(const uint32_t *a, const uint32_t *b, uint32_t *out, long *cycles,
                     uint8_t *saturated, size_t n)
{
    for (size_t i = 0; i < n; ++i) {
        int sat;
        out[i] = hc11_mult(a[i], b[i], cycles ? &cycles[i] : NULL, &sat);
        if (saturated) saturated[i] = (uint8_t)sat;
    }
}

uint32_t hc11_sm_add(uint32_t a, uint32_t b, int *saturated)
{
    uint32_t sa = (a >> 16) & 0xFF, sb = (b >> 16) & 0xFF;
    uint32_t ma = a & 0xFFFF, mb = b & 0xFFFF;
    int neg_a = (sa & 0x80) != 0, neg_b = (sb & 0x80) != 0;
    if (saturated) *saturated = 0;
    if (neg_a == neg_b) {
        uint32_t m = ma + mb;
        if (m > 0xFFFF) { m = 0xFFFF; if (saturated) *saturated = 1; }
        return (neg_a ? 0x800000u : 0) | m;
    }
    if (ma >= mb) return (neg_a ? 0x800000u : 0) | (ma - mb);
    return (neg_b ? 0x800000u : 0) | (mb - ma);
}

uint32_t hc11_sm_sub(uint32_t a, uint32_t b, int *saturated)
{
    return hc11_sm_add(a, b ^ 0x800000u, saturated);
}

/* ==== The tracking precompensator on the same chip (docs/precomp.md "Tracking on the 68HC11").
   Not a thesis listing: the float64 tracking precompensator (services/algorithms/precomp/
   tracking.py), centred, fixed pole (gamma_a = 0), written in the listing's style, with its
   instructions and 3-byte 8.8 sign-magnitude numbers, one helper call per instruction. */

static void eora_imm(hc11_state *s, uint8_t m) { s->a ^= m; nz8(s, s->a); cyc(s, T_EORA_IMM); }

/* ldd src; std dst; ldaa src+2; staa dst+2: a 3-byte copy (14 E-cycles) */
static void t_ld3(hc11_state *s, int dst, int src)
{
    ldd_dir(s, src);
    std_dir(s, dst);
    ldaa_dir(s, src + 2);
    staa_dir(s, dst + 2);
}
/* ldaa src; eora #$80; staa dst; ldd src+1; std dst+1: a negated copy (16) */
static void t_ld3neg(hc11_state *s, int dst, int src)
{
    ldaa_dir(s, src);
    eora_imm(s, 0x80);
    staa_dir(s, dst);
    ldd_dir(s, src + 1);
    std_dir(s, dst + 1);
}
/* ldd src; std dst+1; ldaa #sign; staa dst: a 16-bit magnitude word as a 3-byte number (13) */
static void t_ld16(hc11_state *s, int dst, int src, uint8_t sign)
{
    ldd_dir(s, src);
    std_dir(s, dst + 1);
    ldaa_imm(s, sign);
    staa_dir(s, dst);
}

/* SBRSUMA: SalMult = AA + BB in sign-magnitude, magnitudes saturating to $FFFF (same signs);
   different signs subtract the smaller magnitude from the larger and take its sign (AA's on a
   tie): 39 (same signs), 42 (saturated), 36 (|AA| >= |BB|), 48 E-cycles, RTS included. */
long hc11t_sbrsuma(hc11t_state *t)
{
    hc11_state *s = &t->cpu;
    long c0 = s->cnt.cycles;
    const int AA = HC11_AA, BB = HC11_BB, SM = HC11_SALMULT;
    ldaa_dir(s, AA);
    eora_dir(s, BB);
    if (!br(s, s->n)) { /* bmi Resta not taken: same signs */
        ldd_dir(s, AA + 1);
        addd_val(s, rd16(s, BB + 1), T_ADDD_DIR);
        if (!br(s, !s->c)) { /* bcc Sum1 not taken */
            ++t->add_sat;
            ldd_imm(s, 0xFFFF);
        }
        std_dir(s, SM + 1); /* Sum1 */
        ldaa_dir(s, AA);
        (void)br(s, 1);     /* bra FinSuma */
    } else {                /* Resta */
        ldd_dir(s, AA + 1);
        subd_val(s, rd16(s, BB + 1), T_SUBD_DIR);
        if (br(s, !s->c)) { /* bcc Res1: |AA| >= |BB| */
            std_dir(s, SM + 1);
            ldaa_dir(s, AA);
        } else {
            ldd_dir(s, BB + 1);
            subd_val(s, rd16(s, AA + 1), T_SUBD_DIR);
            std_dir(s, SM + 1);
            ldaa_dir(s, BB);
            (void)br(s, 1); /* bra FinSuma */
        }
    }
    staa_dir(s, SM);        /* FinSuma */
    rts(s);
    return s->cnt.cycles - c0;
}

static void call_suma(hc11t_state *t) { jsr(&t->cpu); hc11t_sbrsuma(t); }

/* dst = c1 v1 + c2 v2 on 3-byte variables (v2 the 16-bit word yy when v2_word): two SBRMULT,
   one SBRSUMA, the first product parked in T1. */
static void t_lin2(hc11t_state *t, int c1, int v1, int c2, int v2, int v2_word, int dst)
{
    hc11_state *s = &t->cpu;
    t_ld3(s, HC11_AA, c1);
    t_ld3(s, HC11_BB, v1);
    call_mult(s);
    t_ld3(s, HC11T_T1, HC11_SALMULT);
    t_ld3(s, HC11_AA, c2);
    if (v2_word) t_ld16(s, HC11_BB, v2, 0x00);
    else t_ld3(s, HC11_BB, v2);
    call_mult(s);
    t_ld3(s, HC11_AA, HC11_SALMULT);
    t_ld3(s, HC11_BB, HC11T_T1);
    call_suma(t);
    t_ld3(s, dst, HC11_SALMULT);
}

/* SBRRADIN: rr = ADR2 * $0013 (r_{t+m}, the second channel of SBRADIN's conversion scan). */
long hc11t_sbrradin(hc11t_state *t, uint8_t adr2)
{
    hc11_state *s = &t->cpu;
    long c0 = s->cnt.cycles;
    t->adr2 = adr2;
    s->a = adr2; cyc(s, T_LDAA_EXT); /* ldaa ADR2 */
    ldab_imm(s, 0x00);
    std_dir(s, HC11_AA + 1);
    ldd_imm(s, HC11_AD_FACTOR);
    std_dir(s, HC11_BB + 1);
    stab_dir(s, HC11_AA);
    stab_dir(s, HC11_BB);
    call_mult(s);
    ldd_dir(s, HC11_SALMULT + 1);
    std_dir(s, HC11T_RR);
    rts(s);
    return s->cnt.cycles - c0;
}

/* SBRFILT: x = a x + (1 - a) rfm, rf of m = 4 samples ago through the model's unit-gain pole. */
long hc11t_sbrfilt(hc11t_state *t)
{
    long c0 = t->cpu.cnt.cycles;
    t_lin2(t, HC11T_APOLE, HC11T_X, HC11T_A1, HC11_RFM, 0, HC11T_X);
    rts(&t->cpu);
    return t->cpu.cnt.cycles - c0;
}

/* SBRADAPTT: dx = x - x0; yhat = y0 + b dx; e = yhat - yy;
   b(t+1) = b + gamma dx e/(1 + dx^2) (gamma = $80:mag < 0), clamped to PMin/PMax: SBRADAPTA's
   normalisation, division, sign and clamp code, on the deviation dx. */
long hc11t_sbradapta(hc11t_state *t)
{
    hc11_state *s = &t->cpu;
    long c0 = s->cnt.cycles;
    const int AA = HC11_AA, BB = HC11_BB, SM = HC11_SALMULT, AUX = HC11_AUX;
    t_ld3(s, AA, HC11T_X);
    t_ld3neg(s, BB, HC11T_X0);
    call_suma(t);
    t_ld3(s, HC11T_DX, SM);      /* dx = x - x0 */
    t_ld16(s, AA, HC11_PARB, 0x00);
    t_ld3(s, BB, HC11T_DX);
    call_mult(s);                /* SalMult = b dx */
    t_ld3(s, AA, SM);
    t_ld3(s, BB, HC11T_Y0);
    call_suma(t);
    t_ld3(s, HC11T_YHAT, SM);    /* yhat = y0 + b dx */
    t_ld3(s, AA, SM);
    t_ld16(s, BB, HC11_YY, 0x80);
    call_suma(t);
    t_ld3(s, HC11T_ERR, SM);     /* e = yhat - yy */
    t_ld3(s, AA, HC11T_DX);
    t_ld3(s, BB, SM);
    call_mult(s);                /* SalMult = dx e */
    t_ld3(s, AA, SM);
    t_ld3(s, BB, HC11_GAMMA);
    call_mult(s);                /* SalMult = gamma dx e */
    t_ld3(s, AUX, SM);
    parb_step(s, HC11T_DX);      /* ParB -/+= gamma dx e/(1 + dx^2), as SBRADAPTA */
    cpd_val(s, rd16(s, HC11T_PMIN), T_CPD_DIR); /* the bounds live in RAM: cpd/ldd direct */
    if (!br(s, !s->n)) {
        ++s->cnt.clamp_min;
        ldd_dir(s, HC11T_PMIN);
        std_dir(s, HC11_PARB);
    }
    ldd_dir(s, HC11_PARB);
    cpd_val(s, rd16(s, HC11T_PMAX), T_CPD_DIR);
    if (!br(s, s->n)) {
        ++s->cnt.clamp_max;
        ldd_dir(s, HC11T_PMAX);
        std_dir(s, HC11_PARB);
    }
    rts(s);
    return s->cnt.cycles - c0;
}

/* SBROPER: the operating point, x0 = lam x0 + (1 - lam) x, y0 = lam y0 + (1 - lam) yy. */
long hc11t_sbroper(hc11t_state *t)
{
    long c0 = t->cpu.cnt.cycles;
    t_lin2(t, HC11T_LAM, HC11T_X0, HC11T_LAM1, HC11T_X, 0, HC11T_X0);
    t_lin2(t, HC11T_LAM, HC11T_Y0, HC11T_LAM1, HC11_YY, 1, HC11T_Y0);
    rts(&t->cpu);
    return t->cpu.cnt.cycles - c0;
}

/* SBRINV: rf1 = x0 + ((rr - a rprev) KInv - y0)/b (KInv = 1/(1 - a) in 8.8); rprev = rr. */
long hc11t_sbrinv(hc11t_state *t)
{
    hc11_state *s = &t->cpu;
    long c0 = s->cnt.cycles;
    const int AA = HC11_AA, BB = HC11_BB, SM = HC11_SALMULT, T1 = HC11T_T1;
    t_ld3(s, AA, HC11T_APOLE);
    t_ld16(s, BB, HC11T_RPREV, 0x00);
    call_mult(s);                /* a rprev */
    t_ld16(s, AA, HC11T_RR, 0x00);
    t_ld3neg(s, BB, SM);
    call_suma(t);                /* rr - a rprev */
    t_ld3(s, AA, SM);
    t_ld3(s, BB, HC11T_KINV);
    call_mult(s);                /* rt = (rr - a rprev)/(1 - a) */
    t_ld3(s, AA, SM);
    t_ld3neg(s, BB, HC11T_Y0);
    call_suma(t);                /* rt - y0 */
    ldd_dir(s, SM + 1);          /* T1 = (rt - y0)/b: IDIV + FDIV as SBRBINV */
    ldx_dir(s, HC11_PARB);
    if (div88(s, T1)) {
        ldd_imm(s, 0xFFFF);
        std_dir(s, T1 + 1);
    } else {
        ldx_dir(s, HC11_PARB);
        fdiv(s);
        xgdx(s);
        staa_dir(s, T1 + 2);
        (void)br(s, 1);
    }
    ldaa_dir(s, SM);             /* b > 0: the quotient has the sign of rt - y0 */
    staa_dir(s, T1);
    t_ld3(s, AA, HC11T_X0);
    t_ld3(s, BB, T1);
    call_suma(t);
    t_ld3(s, HC11_RF1, SM);      /* rf1 = x0 + (rt - y0)/b */
    ldd_dir(s, HC11T_RR);
    std_dir(s, HC11T_RPREV);
    rts(s);
    return s->cnt.cycles - c0;
}

void hc11t_init(hc11t_state *t, uint16_t gamma_mag, uint16_t parb0, uint16_t pmin, uint16_t pmax,
                uint16_t a_mag, uint16_t kinv_mag, uint16_t lam_mag)
{
    int conv = t->cpu.adc_conv_cycles, entry = t->cpu.isr_entry_cycles;
    hc11t_state z = {0};
    *t = z;
    t->cpu.adc_conv_cycles = conv;
    t->cpu.isr_entry_cycles = entry;
    hc11_init(&t->cpu);
    hc11_state *s = &t->cpu;
    hc11_put3(s, HC11_GAMMA, 0x800000u | gamma_mag);
    wr16(s, HC11_PARB, parb0);
    wr16(s, HC11T_PMIN, pmin);
    wr16(s, HC11T_PMAX, pmax);
    hc11_put3(s, HC11T_APOLE, a_mag);
    hc11_put3(s, HC11T_A1, (uint32_t)(0x0100 - a_mag) & 0xFFFF);
    hc11_put3(s, HC11T_KINV, kinv_mag);
    hc11_put3(s, HC11T_LAM, lam_mag);
    hc11_put3(s, HC11T_LAM1, (uint32_t)(0x0100 - lam_mag) & 0xFFFF);
}

long hc11t_step(hc11t_state *t, uint8_t adr1, uint8_t adr2)
{
    hc11_state *s = &t->cpu;
    long c0 = s->cnt.cycles;
    cyc(s, s->isr_entry_cycles);
    /* SVTOC1 as the static program: ldd TCNT; ldaa #$80; staa TFLG1; ldd TOC1; addd; std TOC1 */
    cyc(s, T_LDD_EXT + T_LDAA_IMM + T_STAA_EXT + T_LDD_EXT + T_ADDD_IMM + T_STD_EXT);
    long c = s->cnt.cycles;
    jsr(s);
    hc11_sbradin(s, adr1);       /* (ADCTL = $30 scans AN0, AN1 into ADR1, ADR2: same timing) */
    ldd_dir(s, HC11_EAD);
    std_dir(s, HC11_YY);
    jsr(s);
    hc11t_sbrradin(t, adr2);
    t->cyc_adin = s->cnt.cycles - c;
    c = s->cnt.cycles;
    jsr(s);
    hc11t_sbrfilt(t);
    t->cyc_filt = s->cnt.cycles - c;
    c = s->cnt.cycles;
    jsr(s);
    hc11t_sbradapta(t);
    t->cyc_adapta = s->cnt.cycles - c;
    c = s->cnt.cycles;
    jsr(s);
    hc11t_sbroper(t);
    t->cyc_oper = s->cnt.cycles - c;
    c = s->cnt.cycles;
    jsr(s);
    hc11t_sbrinv(t);
    t->cyc_inv = s->cnt.cycles - c;
    /* SDA = rf1, or 0 when rf1 < 0 (the D/A has no negative words): ldaa rf1; bmi; ldd; std */
    ldaa_dir(s, HC11_RF1);
    if (br(s, s->n)) {
        ++t->rf_neg;
        ldd_imm(s, 0x0000);
    } else {
        ldd_dir(s, HC11_RF1 + 1);
        (void)br(s, 1);
    }
    std_dir(s, HC11_SDA);
    c = s->cnt.cycles;
    jsr(s);
    hc11_sbrcorr(s);
    t->cyc_corr = s->cnt.cycles - c;
    c = s->cnt.cycles;
    jsr(s);
    hc11_sbrdaout(s);
    t->cyc_daout = s->cnt.cycles - c;
    cyc(s, T_RTI);
    ++s->steps;
    t->cyc_isr = s->cnt.cycles - c0;
    return t->cyc_isr;
}
