"""The distillation column's data (book ch. 10, Table 1), the choices the book leaves open
(:data:`RECONSTRUCTION`) and the column's errors; the model is
:mod:`torchdnn.plants.distillation`."""

from __future__ import annotations

#: Table 1 of book ch. 10 (per component j = 1..5).
MW = (30.0, 50.0, 90.0, 130.0, 300.0)
HVAP = (100.0, 90.0, 70.0, 80.0, 80.0)          # Btu/lb at the normal boiling point
HCAPV = (0.2, 0.4, 0.3, 0.3, 0.3)               # Btu/(lb R)
HCAPL = (0.6, 0.6, 0.5, 0.4, 0.4)               # Btu/(lb R)
VP1 = (14.7, 14.7, 14.7, 14.7, 14.7)            # psia at T1
VP2 = (50.0, 500.0, 150.0, 150.0, 150.0)        # psia at T2
T1 = (470.0, 550.0, 610.0, 670.0, 820.0)        # R (normal boiling points)
T2 = (500.0, 660.0, 660.0, 760.0, 880.0)        # R
#: Our choice (not in Table 1): liquid mass densities, g/cm^3.
RHO = (0.55, 0.62, 0.70, 0.75, 0.85)
IN_TO_DM = 0.254  # 1 inch in dm (1 dm^3 = 1 l)

#: Plant choices the book leaves open or contradicts (numbered; the controller's are in
#: :data:`torchdnn.studies.column.control.CONTROLLER_RECONSTRUCTION`).
RECONSTRUCTION = {
    "P1 temperature unit": "Table 1 prints T1, T2 in degrees F and the text (10.5) says K; "
                           "read as degrees R (T1 = normal boiling point: VP1 = 14.7 psia "
                           "= 1 atm; as F or K the boiling points of comp. 1-5 would be "
                           "unphysical for the psia/Btu data)",
    "P2 enthalpy unit": "Table 1 prints HVAP, HCAP in Btu/mol; read per lb (Btu/lb, "
                        "Btu/(lb R)) and multiplied by MW (C2j = HCAPV_j MW_j, C3j = "
                        "HCAPL_j MW_j, C1j = (C3j - C2j) T1j + HVAP_j MW_j)",
    "P3 pressure": "linear from P_top on stage 1 to P_bottom on stage n",
    "P4 densities": f"liquid densities rho = {RHO} g/cm^3 (not in Table 1)",
    "P5 tray volume": "CS = tray area (72 in diameter) x weir height (0.75 in) = 50.0 l; "
                      "the Francis crest over the weir neglected (M_i = CS g(x_i) has no "
                      "flow term); weir length 48 in unused",
    "P6 condenser/reboiler holdups": "M_D = M_B = 500 mol, constant",
    "P7 feed state": "liquid L_f at its bubble point at P_f; vapour V_f of the same "
                     "composition z in the experiments (vapour_feed='same'; "
                     "'equilibrium': y_F = z p(T_F) / P_f)",
    "P8 feed composition": "z = (0.15, 0.15, 0.13, 0.12, 0.45): makes the set point "
                           "(0.3, 0.9) attainable; no z makes more than one attainable",
    "P9 energy balance": "experiments: constant molar overflow (enthalpy='equimolar'); the "
                         "printed 10.9 (enthalpy='book') and its exact form ('exact') are "
                         "infeasible with Table 1 (see energy_balance_variants)",
    "P10 Raoult": "y = x p / sum x p (= x p / P at the bubble point): sum y = 1 exactly",
    "P11 start": "uniform start, every stage at the feed composition",
}


class BubblePointError(RuntimeError):
    """Newton did not solve the bubble-point equation (10.6) to ``newton_tol``."""

    def __init__(self, message: str, *, stage: int, time: float, sample: int):
        super().__init__(message)
        self.stage, self.time, self.sample = stage, time, sample


class InfeasibleOperation(RuntimeError):
    """A product or internal flow is not positive: the operating point has no solution
    with the given reflux/boil-up (``balance`` names the equation, ``time`` in s)."""

    def __init__(self, message: str, *, balance: str, time: float, sample: int, value: float):
        super().__init__(message)
        self.balance, self.time, self.sample, self.value = balance, time, sample, value
