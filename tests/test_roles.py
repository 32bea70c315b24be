"""Model roles in the kernel ABI (own-models issue, items 1 and 2): where roles come from, their unit
conversion factors, and the fibre on models other than Shorten against independent computations."""
from pathlib import Path

import numpy as np
import pytest
from conftest import compiled
from scipy.integrate import solve_ivp
from scipy.sparse import bmat, csr_matrix, diags, identity, kron

from myoforge.codegen import CellMLError
from myoforge.runtime import Kernel
from myoforge.runtime.errors import ModelRoleError
from myoforge.runtime.fibre import CellRoles, Fibre, FibreParameters

MODELS = Path(__file__).parent / "models"
HH = MODELS / "hh_axon.cellml"
HH_SI = MODELS / "hh_axon_si.cellml"  # the same model in V, s, uA/mm^2, uF/mm^2
BR = MODELS / "beeler_reuter_1977.cellml"
HH_ROLES = {"voltage": "membrane/V", "stimulus": "membrane/i_stim", "capacitance": "membrane/Cm"}
BR_ROLES = {"voltage": "membrane/V", "stimulus": "membrane/Istim", "capacitance": "membrane/C"}
OXMETA = "https://chaste.comlab.ox.ac.uk/cellml/ns/oxford-metadata#"


def _with_oxmeta(tmp_path, terms: dict) -> Path:
    """Beeler-Reuter with oxmeta annotations {cmeta id: term} added to its RDF."""
    text = BR.read_text()
    rdf = "".join(f'<rdf:Description rdf:about="#{ident}"><bqbiol:is xmlns:bqbiol="http://biomodels.net/'
                  f'biology-qualifiers/" rdf:resource="{OXMETA}{term}"/></rdf:Description>'
                  for ident, term in terms.items())
    text = text.replace("<rdf:RDF>", "<rdf:RDF>" + rdf, 1)
    path = tmp_path / "br_oxmeta.cellml"
    path.write_text(text)
    return path


# -- sources and precedence ----------------------------------------------------------------------------

def test_bundled_roles_come_from_models_toml():
    k = Kernel("shorten_fast")
    assert k.roles["voltage"]["name"] == "wal_environment/vS"
    assert k.roles["voltage"]["source"] == "cellml_models/models.toml"
    assert k.roles["crossbridge_a2"]["name"] == "razumova/A_2"
    assert k.roles["time"]["factor"] == 1.0 and k.roles["time"]["source"] == "the variable of integration"


def test_roles_from_oxmeta_then_file_then_caller(tmp_path, fresh_cache):
    """oxmeta annotations are the last source: a parameter file's [roles] table wins over them, and the
    caller's roles over both; each role records where it came from."""
    from myoforge.codegen.pipeline import generate

    path = _with_oxmeta(tmp_path, {"membrane_V": "membrane_voltage", "membrane_C": "membrane_capacitance"})
    ir = generate(path).ir
    assert ir.roles["voltage"]["name"] == "membrane/V" and ir.roles["voltage"]["source"] == "oxmeta:membrane_voltage"
    assert ir.roles["capacitance"]["factor"] == pytest.approx(100.0)  # uF/mm^2 -> uF/cm^2
    assert [v.qname for v in ir.parameters] == ["membrane/C"]  # a capacitance role becomes a parameter
    pfile = tmp_path / "values.toml"
    pfile.write_text('[roles]\nvoltage = "membrane/V"\nstimulus = "membrane/Istim"\n')
    ir = generate(path, parameter_file=pfile).ir
    assert ir.roles["voltage"]["source"] == f"{pfile} [roles]"
    assert ir.roles["stimulus"]["name"] == "stimulus_protocol/Istim"  # the equivalence set's analysed variable
    assert ir.roles["capacitance"]["source"] == "oxmeta:membrane_capacitance"
    ir = generate(path, parameter_file=pfile, roles={"voltage": "sodium_current/V"}).ir
    assert ir.roles["voltage"]["source"] == "roles=" and ir.roles["voltage"]["given"] == "sodium_current/V"
    assert ir.roles["voltage"]["name"] == "membrane/V"
    assert ir.roles["stimulus"]["source"] == f"{pfile} [roles]"


def test_an_annotation_that_does_not_fit_is_ignored_with_a_note(tmp_path):
    """oxmeta naming a constant as the membrane voltage: not a state, so not a role (noted), while the same
    mistake given explicitly is an error naming the role, the variable and why."""
    from myoforge.codegen.pipeline import generate

    path = _with_oxmeta(tmp_path, {"membrane_C": "membrane_voltage"})
    ir = generate(path).ir
    assert "voltage" not in ir.roles
    assert any("membrane/C" in n and "ignored" in n for n in ir.role_notes)
    with pytest.raises(CellMLError, match="role voltage .* sodium_current/E_Na, a constant variable; it must be a "
                                          "state"):
        generate(BR, roles={"voltage": "sodium_current/E_Na"})  # in mV, but a constant
    with pytest.raises(CellMLError, match="role voltage .* membrane/C in 'uF_per_mm2', which does not convert"):
        generate(BR, roles={"voltage": "membrane/C"})
    with pytest.raises(CellMLError, match="role capacitance .* does not convert to uF/cm"):
        generate(BR, roles={"capacitance": "sodium_current/g_Na"})
    with pytest.raises(CellMLError, match="unknown role 'membrane'"):
        generate(BR, roles={"membrane": "membrane/V"})
    with pytest.raises(CellMLError, match="no variable 'W'"):
        generate(BR, roles={"voltage": "membrane/W"})


def test_a_missing_role_lists_the_candidates_with_their_units(fresh_cache):
    """No guessing by name: the HH axon compiled without roles cannot drive a fibre, and the error lists
    the variables whose units would convert (the only mV state; the time-only current)."""
    k = Kernel(compiled(HH))
    with pytest.raises(ModelRoleError) as exc:
        Fibre(k, FibreParameters(length=2.0, dx=0.1))
    text = str(exc.value)
    assert "no 'voltage' role" in text and "--role voltage=" in text and "membrane/V [mV]" in text
    k = Kernel(compiled(HH, roles={"voltage": "membrane/V"}))
    with pytest.raises(ModelRoleError, match=r"no 'stimulus' role(.|\n)*stimulus/i_stim \[uA_per_cm2\]"):
        Fibre(k, FibreParameters(length=2.0, dx=0.1))


def test_cli_role_option(tmp_path, capsys, fresh_cache):
    from myoforge.cli import main

    args = ["simulate-fibre", "--model", str(HH), "--duration", "3", "--length", "4", "--dx", "0.1"]
    assert main(args) == 2
    assert "--role voltage=" in capsys.readouterr().err
    assert main(args + [f"--role={r}={n}" for r, n in HH_ROLES.items()]) == 0
    out = capsys.readouterr().out
    assert "conduction velocity" in out
    assert main(["simulate-fibre", "--duration", "1", "--role", "voltage=x/y"]) == 2
    assert "bundled shorten_fast" in capsys.readouterr().err
    assert main(args + ["--role", "voltage"]) == 2
    assert "ROLE=component/variable" in capsys.readouterr().err


# -- unit conversion -----------------------------------------------------------------------------------

def test_roles_in_volts_seconds_and_per_mm2_give_the_same_trace(fresh_cache):
    """hh_axon_si.cellml is hh_axon.cellml with V in volts, t in seconds, the stimulus in uA/mm^2 and C_m in
    uF/mm^2 (libcellml converts inside the model).  The factors come from the unit definitions (1000, 1000,
    100, 100), and the fibre gives the same potential in mV, node by node."""
    a = Kernel(compiled(HH, roles=HH_ROLES))
    b = Kernel(compiled(HH_SI, roles=HH_ROLES | {"stimulus": "stimulus/i_stim"}))
    assert b.roles["voltage"]["factor"] == pytest.approx(1000.0) and b.roles["time"]["factor"] == pytest.approx(1000.0)
    assert b.roles["stimulus"]["factor"] == pytest.approx(100.0) and b.roles["capacitance"]["factor"] == pytest.approx(100.0)
    from myoforge.runtime import simulate

    va = simulate(a, 30.0, dt_out=0.05, rtol=1e-9, atol=1e-11)["membrane/V"]
    vb = simulate(b, 0.03, dt_out=5e-5, rtol=1e-9, atol=1e-11)["membrane/V"] * 1000.0
    assert va.max() > 30.0 and np.max(np.abs(va - vb)) < 1e-4  # the model's own 40 uA/cm^2 pulse at 10 ms
    runs = [Fibre(k, FibreParameters(length=4.0, dx=0.05)).run(4.0, dt_record=0.1) for k in (a, b)]
    assert runs[0].V.max() > 30.0
    assert np.allclose(runs[0].V, runs[1].V, rtol=0, atol=1e-8)
    assert np.allclose(runs[0].activation_time, runs[1].activation_time, rtol=1e-10, equal_nan=True)


def test_a_stimulus_per_capacitance_needs_a_capacitance(fresh_cache):
    """hh_small's stimulus is in mV/ms, i.e. A/F: the fibre needs the membrane's specific capacitance, and a
    capacitance_value makes it run (the stimulus converted by it)."""
    k = Kernel(compiled(MODELS / "hh_small.cellml", roles={"voltage": "membrane/V", "stimulus": "membrane/i_stim"}))
    assert k.roles["stimulus"]["runtime_units"] == "A/F"
    with pytest.raises(ValueError, match="capacitance_value"):
        Fibre(k, FibreParameters(length=2.0, dx=0.1))
    f = Fibre(k, FibreParameters(length=2.0, dx=0.1, stimulus_current=50.0),
              roles=CellRoles.for_kernel(k, capacitance_value=1.0))
    r = f.run(1.0, dt_record=0.1)
    assert r.V[1, 0] > r.V[1, -1] + 1.0


# -- the fibre on other excitable models, against independent computations ------------------------------

def _crossing_times(t, V, threshold=-20.0):
    """First upward crossing of ``threshold`` per node, linearly interpolated."""
    out = np.full(V.shape[1], np.nan)
    for j in range(V.shape[1]):
        k = np.nonzero((V[:-1, j] < threshold) & (V[1:, j] >= threshold))[0]
        if len(k):
            k = k[0]
            out[j] = t[k] + (threshold - V[k, j]) * (t[k + 1] - t[k]) / (V[k + 1, j] - V[k, j])
    return out


def _cv(t, x, V, lo=2.0, hi=4.0):
    act = _crossing_times(t, V)
    sel = (x >= lo) & (x <= hi)
    return float(np.polyfit(act[sel], x[sel], 1)[0])  # mm/ms = m/s


def _laplacian(n, dx, D):
    """Second differences with no-flux ends (ghost nodes): the lumped-mass linear FE operator."""
    L = diags([np.ones(n - 1), -2 * np.ones(n), np.ones(n - 1)], [-1, 0, 1]).tolil()
    L[0, 1] = L[n - 1, n - 2] = 2.0
    return (D / dx ** 2) * L.tocsr()


FIBRE = dict(length=6.0, dx=0.05)
P = FibreParameters(**FIBRE)
D_MONO = P.sigma_i * P.sigma_e / (P.sigma_i + P.sigma_e) / (P.Am * 0.01)  # mm^2/ms, C_m = 1 uF/cm^2


def _mol(f, z0, pattern, duration, pulse):
    """Method of lines with SciPy's BDF at rtol 1e-8: the pulse, then the rest; V sampled every 5 us."""
    s1 = solve_ivp(f, (0, pulse), z0, method="BDF", args=(True,), rtol=1e-8, atol=1e-9, jac_sparsity=pattern,
                   t_eval=np.linspace(0, pulse, 21))
    ts = np.clip(np.arange(pulse, duration + 1e-12, 0.005), pulse, duration)
    s2 = solve_ivp(f, (pulse, duration), s1.y[:, -1], method="BDF", args=(False,), rtol=1e-8, atol=1e-9,
                   jac_sparsity=pattern, t_eval=ts)
    return np.concatenate([s1.t, s2.t[1:]]), np.concatenate([s1.y, s2.y[:, 1:]], axis=1).T


def _hh_reference_cv():
    """Hodgkin-Huxley written out here by hand (not generated), as a monodomain cable."""
    n = P.n_nodes()
    L = _laplacian(n, P.dx, D_MONO)
    I_s = 100 * P.stimulus_current / P.Am  # uA/cm^2 at node 0

    def f(t, z, stim):
        V, m, h, g = z[:n], z[n:2 * n], z[2 * n:3 * n], z[3 * n:]
        am, bm = 0.1 * (V + 40) / (1 - np.exp(-(V + 40) / 10)), 4 * np.exp(-(V + 65) / 18)
        ah, bh = 0.07 * np.exp(-(V + 65) / 20), 1 / (1 + np.exp(-(V + 35) / 10))
        an, bn = 0.01 * (V + 55) / (1 - np.exp(-(V + 55) / 10)), 0.125 * np.exp(-(V + 65) / 80)
        i_ion = 120 * m ** 3 * h * (V - 50) + 36 * g ** 4 * (V + 77) + 0.3 * (V + 54.387)
        dV = L @ V - i_ion
        if stim:
            dV[0] += I_s
        return np.concatenate([dV, am * (1 - m) - bm * m, ah * (1 - h) - bh * h, an * (1 - g) - bn * g])

    eye = identity(n)
    pattern = bmat([[L != 0, eye, eye, eye], [eye, eye, None, None], [eye, None, eye, None], [eye, None, None, eye]])
    z0 = np.concatenate([np.full(n, v) for v in (-65.0, 0.05293, 0.59612, 0.31768)])
    t, Z = _mol(f, z0, pattern, 6.0, P.stimulus_duration)
    return _cv(t, np.linspace(0, P.length, n), Z[:, :n])


def _kernel_mol_cv(k, duration):
    """The compiled model's right-hand side at every node plus the cable term, by SciPy's BDF: independent of
    the fibre's splitting, time stepping and unit and stimulus conversions (the stimulus is injected here
    in the model's own units, uA/mm^2 for Beeler-Reuter)."""
    n, ns = P.n_nodes(), k.n_states
    iv, iu = k.state_index(k.roles["voltage"]["name"]), k.input_index(k.roles["stimulus"]["name"])
    L = _laplacian(n, P.dx, D_MONO)
    p = np.ascontiguousarray(np.repeat(k.parameters()[:, None], n, 1))
    I_s = P.stimulus_current / P.Am  # uA/mm^2

    def f(t, z, stim):
        Y = z.reshape(n, ns)
        U = np.zeros((k.module.N_INPUTS, n))
        if stim:
            U[iu, 0] = I_s
        dY = np.asarray(k.module.rhs_batch(t, np.ascontiguousarray(Y.T), p, U)).T.copy()
        dY[:, iv] += L @ Y[:, iv]
        return dY.ravel()

    J = k.jacobian_sparse(np.ones(len(k.jac_indices))).toarray() != 0
    E = np.zeros((ns, ns), bool)
    E[iv, iv] = True
    pattern = kron(identity(n), csr_matrix(J | np.eye(ns, dtype=bool))) + kron(L != 0, csr_matrix(E))
    t, Z = _mol(f, np.tile(k.initial_state(), n), pattern, duration, P.stimulus_duration)
    return _cv(t, np.linspace(0, P.length, n), Z.reshape(len(t), n, ns)[:, :, iv])


@pytest.mark.parametrize("model, roles, duration", [(HH, HH_ROLES, 6.0), (BR, BR_ROLES, 20.0)],
                         ids=["hodgkin_huxley", "beeler_reuter"])
def test_a_non_shorten_fibre_propagates_at_the_reference_velocity(model, roles, duration, fresh_cache):
    """A neuronal (HH 1952, 4 states) and a cardiac (Beeler-Reuter 1977, 8 states, currents in uA/mm^2)
    model on the fibre (monodomain coupling, lumped mass: the same spatial operator as the reference),
    against a method-of-lines solution: the CV error is below 1 % at dt = 0.01 ms and halves with dt
    (the splitting is first order), so the fibre converges to the reference."""
    k = Kernel(compiled(model, roles=roles))
    reference = _hh_reference_cv() if model == HH else _kernel_mol_cv(k, duration)
    cvs = []
    for dt in (0.01, 0.005):
        r = Fibre(k, P, dt=dt, coupling="implicit", lumped_mass=True).run(duration, dt_record=0.01)
        assert r.V.max() > 20.0
        cvs.append(_cv(r.t, r.x, r.V))
    errors = [abs(cv / reference - 1) for cv in cvs]
    assert errors[0] < 0.01, (cvs, reference)
    assert 1.5 < errors[0] / errors[1] < 2.6, (cvs, reference)
    assert 0.5 < reference < 5.0  # m/s: plausible for these tissue constants (thesis 3.2.3)


def test_a_stimulus_written_with_the_other_sign_is_flipped(tmp_path, fresh_cache):
    """dV/dt = -(I_stim + I_ion)/C_m with a negative amplitude (the cardiac convention) is the same model:
    the fibre measures the stimulus gain's sign, so a positive fibre stimulus still depolarises and the two
    fibres agree."""
    text = HH.read_text()
    old = ("<apply><minus/><ci>i_stim</ci><apply><plus/><ci>i_Na</ci><ci>i_K</ci><ci>i_L</ci></apply></apply>")
    new = "<apply><minus/><apply><plus/><ci>i_stim</ci><ci>i_Na</ci><ci>i_K</ci><ci>i_L</ci></apply></apply>"
    assert old in text
    flipped = tmp_path / "hh_flipped.cellml"
    flipped.write_text(text.replace(old, new).replace('initial_value="40"', 'initial_value="-40"'))
    a = Kernel(compiled(HH, roles=HH_ROLES))
    b = Kernel(compiled(flipped, roles=HH_ROLES))
    runs = [Fibre(k, FibreParameters(length=4.0, dx=0.05)).run(4.0, dt_record=0.1) for k in (a, b)]
    assert runs[0].V.max() > 30.0
    assert np.allclose(runs[0].V, runs[1].V, rtol=0, atol=1e-9)


def test_a_failed_fibre_reaction_step_names_the_node_and_the_state(fresh_cache):
    """The batch solver's failure is reported with the node's state by name and the model re-evaluated there
    (issue 15: the C solvers name the state that failed)."""
    from myoforge.runtime.errors import IntegrationError

    k = Kernel(compiled(HH, roles=HH_ROLES, parameters="all"))
    with pytest.raises(IntegrationError) as info:
        Fibre(k, FibreParameters(length=2.0, dx=0.1), cell_parameters={"membrane/g_Na": 1e9}).run(2.0)
    err = info.value
    assert "node 0 (x = 0 mm)" in str(err) and err.t == 0.0
    assert set(err.state) == set(k.state_names) and err.state["membrane/V"] == pytest.approx(-65.0)
    assert err.culprit.startswith("none non-finite; largest rate d(membrane/V)/dt")
