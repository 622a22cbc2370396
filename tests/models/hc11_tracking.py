"""Independent model of the 68HC11 tracking program (csrc/hc11.c ``hc11t_*``) from its meaning.

Integer math on what each routine computes, written from docs/precomp.md "Tracking on the
68HC11", not from the C: 3-byte numbers ``(sign << 16) | magnitude`` (8.8), products and
divisions from tests/models/hc11.py (``min(floor(|a||b|/256), $FFFF)``, IDIV + FDIV =
``floor(256 D/X)``), sign-magnitude sums by their definition. E-cycles are summed per path from
the M68HC11 instruction table (docs/kernels.md), instruction by instruction as listed below.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from models.hc11 import NEG, div88, mag, mult, mult_cycles, sign

# E-cycles (M68HC11 Reference Manual; docs/kernels.md), direct mode unless named
LDAA, STAA, LDD, STD, LDX = 3, 3, 4, 4, 4
LDAA_IMM, LDAB_IMM, LDD_IMM, LDAA_EXT, EORA_IMM, EORA, CMPA_IMM = 2, 2, 3, 4, 2, 3, 2
ADDD, SUBD, CPD, INC_EXT, IDIV, FDIV, XGDX, STAB = 5, 5, 6, 6, 41, 41, 3, 3
BR, JSR, RTS, RTI = 3, 6, 5, 12
LD3 = LDD + STD + LDAA + STAA  # ldd src; std dst; ldaa src+2; staa dst+2
LD3NEG = LDAA + EORA_IMM + STAA + LDD + STD  # ldaa src; eora #$80; staa dst; ldd src+1; std dst+1
LD16 = LDD + STD + LDAA_IMM + STAA  # ldd word; std dst+1; ldaa #sign; staa dst
ENTRY = 15  # interrupt stacking + vector + BUFFALO's JMP (isr_entry_cycles)
SVTOC1 = 5 + LDAA_IMM + 4 + 5 + 4 + 5  # ldd TCNT; ldaa #$80; staa TFLG1; ldd TOC1; addd #; std TOC1
ADIN = 183  # SBRADIN without its SBRMULT (docs/kernels.md: 183 + SBRMULT, 15 polls of CCF)
CORR = 196  # SBRCorr
DAOUT = 41  # SBRDAOUT without its SBRMULT


def sm_add(a: int, b: int) -> tuple[int, bool, int]:
    """a + b in sign-magnitude: (sum, saturated, SBRSUMA's E-cycles with RTS)."""
    head, tail = LDAA + EORA + BR, STAA + RTS  # ldaa AA; eora BB; bmi Resta ... staa SalMult; rts
    if (sign(a) ^ sign(b)) & NEG == 0:
        m = mag(a) + mag(b)
        sat = m > 0xFFFF
        # ldd AA+1; addd BB+1; bcc Sum1; [ldd #$FFFF]; std SalMult+1; ldaa AA; bra FinSuma
        cyc = head + LDD + ADDD + BR + (LDD_IMM if sat else 0) + STD + LDAA + BR + tail
        return (sign(a) << 16) | min(m, 0xFFFF), sat, cyc
    if mag(a) >= mag(b):  # ldd AA+1; subd BB+1; bcc Res1; Res1: std SalMult+1; ldaa AA
        return (sign(a) << 16) | (mag(a) - mag(b)), False, head + LDD + SUBD + BR + STD + LDAA + tail
    # ldd BB+1; subd AA+1; std SalMult+1; ldaa BB; bra FinSuma
    cyc = head + LDD + SUBD + BR + LDD + SUBD + STD + LDAA + BR + tail
    return (sign(b) << 16) | (mag(b) - mag(a)), False, cyc


def neg(n: int) -> int:
    return n ^ (NEG << 16)


@dataclass
class Program:
    """The tracking ISR's data flow on the RAM's words."""

    gamma: int = (NEG << 16) | 0x0019
    parb: int = 0x01CC
    pmin: int = 0x002E
    pmax: int = 0x0399
    a: int = 0x00B3
    kinv: int = 0x0353
    lam: int = 0x00E6
    rf: list[int] = field(default_factory=lambda: [0, 0, 0, 0, 0])  # rf1, rf2, rf3, rf4, rfm
    x: int = 0
    x0: int = 0
    y0: int = 0
    rprev: int = 0
    cnt: dict[str, int] = field(default_factory=lambda: dict.fromkeys(
        ("mult_sat", "div_sat", "clamp_min", "clamp_max", "inc_wrap", "add_sat", "rf_neg"), 0))
    cyc: dict[str, int] = field(default_factory=dict)

    def _mul(self, a: int, b: int) -> tuple[int, int]:
        p, sat = mult(a, b)
        self.cnt["mult_sat"] += sat
        return p, JSR + mult_cycles(a, b)

    def _add(self, a: int, b: int) -> tuple[int, int]:
        s, sat, c = sm_add(a, b)
        self.cnt["add_sat"] += sat
        return s, JSR + c

    def _lin2(self, c1: int, v1: int, c2: int, v2: int, v2_word: bool) -> tuple[int, int]:
        """c1 v1 + c2 v2: two SBRMULT (the first parked in T1), one SBRSUMA."""
        p1, k1 = self._mul(c1, v1)
        p2, k2 = self._mul(c2, v2)
        s, k3 = self._add(p2, p1)
        return s, 2 * LD3 + k1 + LD3 + LD3 + (LD16 if v2_word else LD3) + k2 + 2 * LD3 + k3 + LD3

    def _div(self, d: int, x: int) -> tuple[int, int]:
        """IDIV (+ FDIV) into an 8.8 magnitude, $FFFF when the integer part overflows a byte."""
        q, sat = div88(d, x)
        self.cnt["div_sat"] += sat
        head = LDD + LDX + IDIV + XGDX + CMPA_IMM + BR  # ldd; ldx; idiv; xgdx; cmpa #0; bne Sat
        # Sat: ldd #$FFFF; std dst+1 | stab dst+1; xgdx; ldx; fdiv; xgdx; staa dst+2; bra
        return q, head + (LDD_IMM + STD if sat else STAB + XGDX + LDX + FDIV + XGDX + STAA + BR)

    def step(self, adr1: int, adr2: int) -> dict[str, int]:
        c = self.cyc
        yy = mag(mult(adr1 << 8, 0x0013)[0])  # SBRADIN
        k_adin = mult_cycles(adr1 << 8, 0x0013)
        rr = mag(mult(adr2 << 8, 0x0013)[0])  # SBRRADIN: ldaa ADR2 (ext) ... as SBRADIN's tail
        k_rr = mult_cycles(adr2 << 8, 0x0013)
        c["adin"] = JSR + ADIN + k_adin + LDD + STD + JSR + (
            LDAA_EXT + LDAB_IMM + STD + LDD_IMM + STD + STAB + STAB + JSR + k_rr + LDD + STD + RTS)
        # SBRFILT: x = a x + (1 - a) rfm
        self.x, k = self._lin2(self.a, self.x, 0x0100 - self.a, self.rf[4], False)
        c["filt"] = JSR + k + RTS
        # SBRADAPTT
        dx, k1 = self._add(self.x, neg(self.x0))
        bdx, k2 = self._mul(self.parb, dx)
        yhat, k3 = self._add(bdx, self.y0)
        e, k4 = self._add(yhat, (NEG << 16) | yy)
        dxe, k5 = self._mul(dx, e)
        aux, k6 = self._mul(dxe, self.gamma)
        sq, k7 = self._mul(mag(dx), mag(dx))
        hi = mag(sq) >> 8
        self.cnt["inc_wrap"] += hi == 0xFF
        den = (((hi + 1) & 0xFF) << 8) | (mag(sq) & 0xFF)  # inc SalMult+1: no carry out
        step, k8 = self._div(mag(aux), den)
        k = (LD3 + LD3NEG + k1 + LD3 + LD16 + LD3 + k2 + LD3 + LD3 + k3 + LD3 + LD3 + LD16 + k4 + LD3
             + 2 * LD3 + k5 + 2 * LD3 + k6 + LD3 + LDD + 2 * STD + LDAA_IMM + 2 * STAA + k7 + INC_EXT
             + k8 + LDAA + EORA + STAA + CMPA_IMM + BR)
        if (sign(aux) ^ sign(sq)) & NEG:  # ldd ParB; subd aux+1; std ParB; bra
            b, k = (self.parb - step) & 0xFFFF, k + LDD + SUBD + STD + BR
        else:  # SUMA: ldd ParB; addd aux+1; std ParB
            b, k = (self.parb + step) & 0xFFFF, k + LDD + ADDD + STD
        k += CPD + BR  # cpd PMin; bpl: bit 15 of b - PMin
        if (b - self.pmin) & 0x8000:
            b, k = self.pmin, k + LDD + STD
            self.cnt["clamp_min"] += 1
        k += LDD + CPD + BR  # ldd ParB; cpd PMax; bmi
        if not (b - self.pmax) & 0x8000:
            b, k = self.pmax, k + LDD + STD
            self.cnt["clamp_max"] += 1
        self.parb = b
        c["adapta"] = JSR + k + RTS
        # SBROPER
        self.x0, k1 = self._lin2(self.lam, self.x0, 0x0100 - self.lam, self.x, False)
        self.y0, k2 = self._lin2(self.lam, self.y0, 0x0100 - self.lam, yy, True)
        c["oper"] = JSR + k1 + k2 + RTS
        # SBRINV
        arp, k1 = self._mul(self.a, self.rprev)
        num, k2 = self._add(rr, neg(arp))
        rt, k3 = self._mul(num, self.kinv)
        d, k4 = self._add(rt, neg(self.y0))
        q, k5 = self._div(mag(d), self.parb)
        rf1, k6 = self._add(self.x0, (sign(d) << 16) | q)
        self.rprev = rr
        c["inv"] = JSR + (LD3 + LD16 + k1 + LD16 + LD3NEG + k2 + LD3 + LD3 + k3 + LD3 + LD3NEG + k4
                          + k5 + LDAA + STAA + LD3 + LD3 + k6 + LD3 + LDD + STD + RTS)
        # SDA = rf1, 0 when negative: ldaa rf1; bmi; ldd rf1+1; bra | ldd #0; std SDA
        if sign(rf1) & NEG:
            sda, k_sda = 0, LDAA + BR + LDD_IMM + STD
            self.cnt["rf_neg"] += 1
        else:
            sda, k_sda = mag(rf1), LDAA + BR + LDD + BR + STD
        self.rf[0] = rf1
        self.rf[1:] = self.rf[:4]  # SBRCorr
        c["corr"] = JSR + CORR
        prod, sat = mult(sda, 0x1840)  # SBRDAOUT
        self.cnt["mult_sat"] += sat
        c["daout"] = JSR + DAOUT + mult_cycles(sda, 0x1840)
        c["isr"] = ENTRY + SVTOC1 + sum(c[r] for r in ("adin", "filt", "adapta", "oper", "inv",
                                                        "corr", "daout")) + k_sda + RTI
        return {"portc": mag(prod) >> 8, "yy": yy, "rr": rr, "rf1": rf1, "parb": self.parb,
                "x": self.x, "x0": self.x0, "y0": self.y0, "yhat": yhat, "e": e, "cycles": c["isr"]}
