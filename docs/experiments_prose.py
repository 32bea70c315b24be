"""What the report says about each experiment beside its numbers: the thesis' own account (quoted from
its text) and whether and why it reproduces. Kept here, with the script that writes the report, so that
the experiment files (docs/experiments/*.toml) hold configuration only."""

PROSE = {
    '5.2.1': {
        'thesis': (
            'Figs. 5.2-5.3: 0.625 mm and 6.25 mm give the same force trace: maximum difference 2.4 %, mean < 1 %.\n'
            "The fit's R^2 is 0.9884 (10 units, 6.25 mm; quoted in 5.2.2); the large units start late and every unit's\n"
            'rate rises with E(t).'
        ),
        'discussion': (
            'Yes, and more closely than in the thesis.  Our MURFs are mapped onto the grid points by arc length with linear\n'
            'interpolation (docs/whole_muscle.md, step 4), and A_1 and A_2 vary slowly along a fibre, so ten times fewer\n'
            "samples change each Gauss point's average little.  Why the thesis' difference is larger we cannot tell from\n"
            'its text (its averaging of grid points onto Gauss points is described only in outline).  The\n'
            "6.25 mm spacing is used by every other experiment, as in the thesis.  R^2 is lower than the thesis' 0.9884\n"
            'for the reasons given under 5.2.3.'
        ),
    },
    '5.2.2': {
        'thesis': (
            'Fig. 5.5, Tables 5.1-5.2: diameters 2000 / 1000 / 500 um with densities 0.01 / 0.04 / 0.16 fibres/mm^2:\n'
            '903 / 3565 / 14577 fibres, force 0.553 / 0.609 / 0.618 (rising as the diameter falls, less at each step),\n'
            'R^2 0.9884 / 0.9950 / 0.9958 (smoother with more fibres).  One muscle per diameter.'
        ),
        'discussion': (
            'The trends reproduce, the sizes do not.  Force rises as the diameter falls, with most of the rise in the first\n'
            'step (2000 to 1000 um), as in the thesis, but by 2 % instead of 10-12 %; R^2 rises with the number of fibres in\n'
            'every seed, as in the thesis.  The thesis explains its force rise by more fibres in the thin distal part of\n'
            "its mesh, where pennation is small; our TA-like mesh is not the thesis' (476 fibres at 2000 um against its\n"
            '903), and we have not measured how the share of distal fibres changes with the diameter in it, so the\n'
            'smaller size of the effect is not explained.  The absolute R^2\n'
            "values are lower than the thesis' for the reasons under 5.2.3.  Three muscle seeds give the same direction;\n"
            'note that with 100 % of the slow units weighted proximally the seed changes the layout little (the\n'
            'territories follow the weighting), so the seed spread here is small by construction.'
        ),
    },
    '5.2.3': {
        'thesis': (
            'Figs. 5.6-5.7: 10 / 30 / 50 units: R^2 0.9884 / 0.9967 / 0.9972 (smoother with more units), the final\n'
            'force rising with the number of units, and the sigmoidal shape of the fit clearer with 30 and 50 units.\n'
            'One muscle per unit count.'
        ),
        'discussion': (
            'The smoothing reproduces, in every seed; the force rise and the sigmoid only in part.  R^2 rises with the\n'
            'number of units (0.944, 0.963, 0.977 on average over three muscles; the thesis 0.988, 0.997, 0.997) and the\n'
            'ripple falls (0.056, 0.040, 0.028): the same fibres in more, smaller units give more, smaller steps.  Our R^2\n'
            "values are lower than the thesis' at every unit count.  Most of our roughness comes after 330 ms, from the\n"
            'largest units, which are fast: they are recruited late and fire at 11-20 Hz (eq. 4.18 at E = 0.7-0.9), rates\n'
            "at which a fast unit's twitches do not fuse (the swings in the figure; the normal muscle of 5.3.1 without\n"
            'weighting, whose fast fibres are spread, has R^2 0.992).  With 100 % of the slow units weighted\n'
            'proximally, the late fast units fill the distal region, where the fibres pull most directly on the\n'
            "tendon (see 5.3.2), so their twitches reach the force undamped.  We cannot tell how the thesis' layout\n"
            "differed.  The final force rises only from 30 to 50 units (by 5 %, against 0.99 at 30 units): the thesis'\n"
            'explanation (more units, more distal fibres recruited early) depends on where the small units lie, and in\n'
            'our layout the distal region belongs to the large fast units whatever the count.  Every fit turns from\n'
            'convex to concave at 320-380 ms (the upper bend of a sigmoid: the rates approach their peaks as E nears 1),\n'
            'with 10 units too; the lower bend is not resolved (some fits turn at 40-80 ms, from early ripple).'
        ),
    },
    '5.3.1': {
        'thesis': (
            'Fig. 5.8: 100 % fast, 100 % slow and the normal 70 % slow muscle.  The starting forces differ (the\n'
            'normalisation of A_1, A_2); the fast muscle fatigues and ends lowest, and its trace is the most variable\n'
            '(faster kinetics; the steps of E(t) show); the normal muscle is a weighted mix, nearer the slow one.'
        ),
        'discussion': (
            'Yes, once the layout is held fixed.  The one-type muscles have no weighting to apply (all units are one\n'
            'type), so they are compared with the normal muscle without weighting ("normal, no weighting", the same\n'
            'configuration as 5.3.2\'s "none"): it is a weighted mix of the two, 0.25 x fast + 0.77 x slow with a residual\n'
            'of 1.4 % of its mean force, close to the 30/70 composition and nearer the slow trace, and it ends between\n'
            'them.  The starting forces differ as in the thesis: the normalised resting A_2 is 0.15 for fast and 0.03\n'
            'for slow (docs/whole_muscle.md), so the fast muscle starts at 5.7 N and the slow one at 1.8 N.  The fast\n'
            "muscle ends lowest of the three unweighted muscles (89 % of the slow one's force) and its trace is the more\n"
            'variable (ripple 0.031 against 0.022).  Its trace does not turn down within 500 ms (final / peak 0.99):\n'
            "every unit's rate and the number of recruited units keep rising with E(t), which hides the fatigue of each\n"
            'fast unit: a single fast cell stimulated at 20 Hz (150 uA/cm^2, 0.5 ms) reaches its A_2 peak at 114 ms and\n'
            "has lost 80 % of it at 1 s, while a slow cell's A_2 still rises at 3 s (the 40 Hz case is in\n"
            'tests/test_slow_model.py).  The proximally weighted normal muscle (the\n'
            "thesis' default) ends below both one-type muscles; that is the layout effect of 5.3.2 (its one fast unit\n"
            'fills the distal region), not a property of the fibre types.'
        ),
    },
    '5.3.2': {
        'thesis': (
            'Fig. 5.9: slow fibres weighted proximally, distally (100 % of them, WTFN 1) or not at all.  Proximal and\n'
            'none are alike; distal ends higher, diverging from the others only after mid-run, as the fast units of the\n'
            'other two begin to fatigue (the distal fibres have the smaller pennation angles).'
        ),
        'discussion': (
            'In part.  As in the thesis, the muscle with its slow fibres distal ends higher than the one with them proximal\n'
            '(by 14 %, in every seed).  Unlike the thesis, the unweighted muscle is not like the proximal one: it ends as\n'
            "high as the distal one.  The layouts say why (mean position of a type's fibres along the line of action, 0\n"
            'distal, 1 proximal, seed 1): proximal weighting puts the slow fibres at 0.68 and leaves the one fast unit, the\n'
            'largest (120 of 476 fibres), at 0.19, filling the distal region; no weighting spreads them (slow 0.54, fast\n'
            '0.60); distal weighting puts the fast unit proximally (0.88).  In our runs the force depends on which fibres\n'
            "are active in the distal region, where pennation is small, which is the thesis' geometric argument.  But the\n"
            'mechanism is not fatigue: the difference between proximal and none grows between 200 and 300 ms, before the\n'
            'fast unit is recruited (331 ms).  Until then the distal region of the proximally weighted muscle holds a fast\n'
            "unit at rest, while in the other two muscles recruited slow fibres lie there.  The thesis' own unweighted\n"
            'muscle was one random draw; in ours, three seeds agree (the spread is in the table).'
        ),
    },
    '5.3.3': {
        'thesis': (
            'Fig. 5.10: densities 0.1 / 0.01 / 0.001 fibres/mm^2 (2000 um fibres): no definite trend; the small\n'
            'differences come from where the fibres lie.  The thesis expected less force and a more variable trace at high\n'
            'density, and blames its volume averaging of A_1, A_2 for a too homogeneous stress field.  One muscle each.'
        ),
        'discussion': (
            'We find a trend, and it does not come from the averaging.  Between 0.1 and 0.01 fibres/mm^2 the muscles are\n'
            'the same to within the seed spread, as in the thesis; at 0.001 the force ends 10 % higher and the trace is\n'
            "smoother (R^2 0.989 against 0.944), in all three seeds.  The reason is the slow units' proximal weighting,\n"
            "not the density itself.  A territory's nominal radius grows as 1/sqrt(density) (eq. 4.15): 6-20 mm at 0.1,\n"
            '20-62 mm at 0.01, 62-195 mm at 0.001, against a muscle 30 x 26 mm across and 257 mm long (territories that\n'
            'hold too few fibres grow in 5 % steps, up to 113-205 mm for the largest unit).  At 0.001 every territory\n'
            "spans a large part of the muscle's length and the weighted centres no longer confine the units: the mean\n"
            "position of the fast unit's fibres along the line of action (0 distal, 1 proximal) moves from 0.19 (0.1 and\n"
            '0.01, the same layout) to 0.33-0.41, and the muscle approaches the unweighted one of 5.3.2 (10.2 N, R^2\n'
            "0.995), for the reason given there.  The thesis' expectation (denser territories, more discrete active\n"
            'regions, less force) needs territories much smaller than the muscle for all units; with 2000 um mechanical\n'
            "fibres and these densities the large units' territories are not.  Our averaging: the coefficient of variation\n"
            'of the per-element active stress at 500 ms is 0.30-0.33 at every density, so the heterogeneity that reaches\n'
            'the mechanics is set by the layout at the scale of the elements (27 Gauss-point sub-boxes each, with few\n'
            '2000 um fibres in each), and density below that scale cannot show.'
        ),
    },
    '5.3.4': {
        'thesis': (
            'Fig. 5.11: 50 units, normal composition, E = 0.8 held for 1.5 s: a very fast rise at the onset, then\n'
            'a gradual fall as the fast units fatigue, with fluctuations that shrink after about 1 s.'
        ),
        'discussion': (
            'The rise and the fatigue reproduce; the shrinking fluctuations do not.  At E = 0.8 every unit is recruited\n'
            'at once (the largest threshold is 0.64), and the force reaches 90 % of its peak within 88 ms and peaks at\n'
            '153 ms, then falls gradually to 80 % of the peak at 1.5 s, still falling slowly, as the thesis says it\n'
            'would if continued.  The fall is what the fast model predicts: at E = 0.8 the fast units (the 7 largest) fire at 16-26 Hz\n'
            "(eq. 4.18), and a single fast cell at 20 Hz loses 80 % of its A_2 peak within 1 s, while a slow cell's\n"
            'A_2 does not fall (5.3.1); we did not run a slow-only muscle under this drive to separate the two.  The\n'
            'ripple (RMS about the 50 ms moving average, divided by the mean) is 0.025, 0.021 and 0.029 over the three\n'
            'half-seconds, so the fluctuations do not shrink after 1 s: in newtons they stay about 0.2 N.  Why we have\n'
            "not found: the fast units' A_2 falls as they fatigue, but whether their twitches or the slow units' carry\n"
            'the late ripple we have not separated.'
        ),
    },
    '5.3.5': {
        'thesis': (
            'Figs. 5.12-5.15: 50 units under FES (eq. 4.23: the largest units first, all recruited units on the\n'
            "stimulator's pulses) with the physiological runs' E(t), at 10, 20, 30, 40 and 50 Hz, for the normal (70 % slow)\n"
            'and a chronically stimulated (95 % slow) muscle; PR, the physiological recruitment of the same muscle.  The onset\n'
            "is delayed until E(t) passes the largest units' FES threshold (0.2 s in the thesis); the pulsatile force grows\n"
            'smoother and rises faster with frequency; at 20-40 Hz the gradient changes near 0.3 s (fast units fatigue\n'
            'before the slow ones join).  The 95 % slow muscle is smoother, with slightly more curvature.'
        ),
        'discussion': (
            "Mostly.  The onset reproduces exactly: every FES run's first pulse is at 200 ms, as in the thesis (0.2 s).\n"
            'Under FES a unit is recruited when E >= 1 - RTE_i (eq. 4.23), so the largest unit needs E >= 1 - 30/47 =\n'
            "0.36, and the step-ramp E(t) (0.1, 0.3, 0.5, ... at the intervals' midpoints) first passes it in the third\n"
            'interval.  The physiological runs start at once (5 ms) with the smallest units.  Smoothness and the rate of\n'
            'force production rise with frequency, as in the thesis: R^2 0.74, 0.95, 0.98, 0.99, 0.99 from 10 to 50 Hz\n'
            "(70 % slow), the ripple over 300-500 ms falls from 0.081 to 0.025, and the fit's slope over 300-400 ms\n"
            'doubles (11 to 23 N/s).  The 95 % slow muscle is smoother at every frequency (R^2 0.90 against 0.74 at 10\n'
            "Hz, 0.98 against 0.95 at 20 Hz), as in the thesis.  The gradient change near 0.3 s is not the thesis': our\n"
            'fits steepen after 300 ms at every frequency (E steps to 0.7 and recruits the next, smaller units) instead\n'
            'of flattening; with the fast units recruited at 200 ms, 100 ms of stimulation at 20-40 Hz is too short for\n'
            "their fatigue to show in our fast model (a single fast cell's A_2 peaks 114-162 ms after the start of a\n"
            '20-40 Hz train, measured with simulate() on the bundled model; see 5.3.1).  The 10 and 20 Hz traces end in\n'
            'the decay between two pulses (one every 100 or 50 ms, the last at 400 or 450 ms), so their final values are\n'
            'troughs, not fatigue.  At 40-50 Hz the FES force ends above the physiological (9.6-10.1 against 9.0 N): every\n'
            "recruited unit fires at the stimulator's rate, above the physiological 8-35 Hz."
        ),
    },
    '5.4': {
        'thesis': (
            'Figs. 5.16-5.17, Tables 5.3-5.4: 50 units.  Phys. Norm.: physiological recruitment, 70 % slow.\n'
            'Inv. Norm.: Table 5.3 on the same muscle; Inv. Slow: Table 5.3 on a 95 % slow muscle; Inv. New: Table 5.4 (lower\n'
            'frequencies, higher E early).  RMS difference to Phys. Norm. (eq. 5.5): 0.027, 0.029, 0.056; between the\n'
            '6th-order fits: 0.023, 0.027, 0.053.'
        ),
        'discussion': (
            "The thesis' tables do not carry over to our muscle; a protocol designed for it does.  How the forces are\n"
            'normalised: the thesis compares the traces on one scale (its Figs. 5.16-5.17 show them together and call\n'
            'the absolute forces "the same"), so the main columns divide both traces\' difference by Phys. Norm.\'s peak.\n'
            "The thesis' RMS values are in its own force units (its Table 5.2 forces are 0.55-0.62),\n"
            'so its 0.027 is perhaps 4-5 % of its peak.  The column "each by its own max" is eq. 5.5 after dividing each\n'
            'trace by its own maximum (shape only).  Inv. Norm. follows Phys. Norm. up to 300 ms (0.05 of the peak),\n'
            'as it was designed to; from 300 ms, E = 1 at 40 Hz drives every unit at 40 Hz, above the physiological\n'
            "8-35 Hz, and the force overshoots by 17 %.  The thesis designed Table 5.3 from its own muscle's curves\n"
            '(Fig. 5.14), where 40 Hz FES evidently did not exceed physiological recruitment; on ours it does (5.3.5:\n'
            '9.6 N against 9.0 N at 500 ms).  As in the thesis, Inv. Slow is further from Phys. Norm. than Inv. Norm.\n'
            '(0.19 against 0.16).  Inv. New as printed (E = 0.1 at 0.2-0.3 s, which recruits no unit under FES) falls\n'
            "to rest for that interval; its RMS over the run comes out below Inv. Norm.'s only because it overshoots\n"
            'less at the end, and read with E = 1 there it is the worst of all.  The designed protocol (below) is 3x\n'
            "closer than Inv. Norm. on our muscle (0.052 of the peak; its 6th-order fit 0.025 from Phys. Norm.'s fit,\n"
            "the level of the thesis' 0.023).  It does not get below 0.027 of the peak in the raw trace: the\n"
            "pulsatile FES force and the physiological trace's late large-unit twitches remain (the interval 300-400 ms\n"
            'contributes most, 0.098 of the peak), and the greedy, interval-by-interval choice on a grid of 6 x 5\n'
            'settings cannot trade one interval against the next.'
        ),
    },
}
