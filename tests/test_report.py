"""`flexcart report`: one self-contained HTML page carrying the numbers of Part 1 and Part 2."""
import re

import numpy as np
import pytest

from flexcart_core.params import load_params
from flexcart_tools import cli, report

# Appendix A values (copied; tests never read the seed).
M1, M2, RG, NG, KT, KB, RA, LA = 0.96, 0.47, 0.00635, 3.71, 0.00767, 0.00767, 2.6, 180e-6
KF, BF, B1, B2, BM, JM = 142.0, 2.2, 0.002, 0.002, 0.000018, 3.90e-7


def hand_g1():
    """G1 of the rig by hand elimination (see test_model), unnormalized."""
    r2 = (NG / RG) ** 2
    me, be, f, ke = M1 + JM * r2, B1 + BM * r2, NG * KT / RG, NG * KB / RG
    c2 = me * (B2 + BF) + M2 * (be + BF)
    c1 = (me + M2) * KF + (be + BF) * (B2 + BF) - BF ** 2
    c0 = KF * (be + B2)
    den = [LA * me * M2, LA * c2 + RA * me * M2, LA * c1 + RA * c2 + ke * f * M2,
           LA * c0 + RA * c1 + ke * f * (B2 + BF), RA * c0 + ke * f * KF, 0.0]
    return f * np.array([BF, KF]), np.array(den)


@pytest.fixture(scope='module')
def page(tmp_path_factory):
    out = tmp_path_factory.mktemp('report')
    code = cli.main(['report', '--out', str(out), '--kp', '30', '--kd', '2', '--scan-points', '11', '11',
                     '--chain-points', '21', '11'])
    assert code == 0
    path = out / report.REPORT_NAME
    assert path.is_file()
    return path.read_text(encoding='utf-8')


@pytest.fixture(scope='module')
def ctx():
    """The inputs of the page above (what `flexcart report` builds from those arguments)."""
    return report.ReportContext(load_params(), kp=30.0, kd=2.0, scan_kp=(-200.0, 200.0, 11),
                                scan_kd=(-10.0, 10.0, 11), chain_kp=(-200.0, 200.0, 21), chain_kd=(-10.0, 10.0, 11))


def section(ctx, key: str) -> dict:
    return report.section_data(ctx, {s.key: s for s in report.SECTIONS}[key])


def test_page_is_self_contained(page):
    assert page.startswith('<!DOCTYPE html>')
    sources = re.findall(r'src="([^"]*)"', page)
    assert sources, 'figures are embedded'
    assert all(s.startswith('data:image/png;base64,') for s in sources)
    assert not re.search(r'(href|src)="(https?:)?//', page)
    assert '<link' not in page and '<script' not in page


def test_poles_section_holds_g1_poles_and_zero_computed_independently(ctx):
    num, den = hand_g1()
    d = section(ctx, 'p1-poles')
    shown = {(f'{r["pole"].real:.7g}', f'{abs(r["pole"].imag):.7g}') for r in d['poles']}
    for p in np.roots(den[:-1]):
        assert (f'{p.real:.7g}', f'{abs(p.imag):.7g}') in shown, p
    assert [f'{z.real:.7g}' for z in d['zeros']] == [f'{-KF / BF:.7g}']     # the zero -Kf/Bf = -64.54545


def test_page_shows_the_sections_numbers(ctx, page):
    # The renderer writes what the sections computed (the numbers themselves are tested on the data).
    for row in section(ctx, 'p1-poles')['poles']:
        assert f'{row["pole"].real:.7g}' in page
    stable = section(ctx, 'p2-stability')['stable_count']
    assert f'<b><span class="count" data-key="stable_count">{stable}</span> of 121 points are stable</b>' in page
    ts = section(ctx, 'p1-stepinfo')['stepinfo']['SettlingTime']
    assert float(re.search(r'<td>SettlingTime</td><td>([0-9.]+)</td>', page).group(1)) == pytest.approx(ts, rel=1e-4)


def test_stepinfo_section_holds_the_velocity_step_metrics(ctx):
    from scipy import signal
    num, den = hand_g1()
    t = np.linspace(0, 3, 300001)
    _, y = signal.step((num, den[:-1]), T=t)
    final = num[-1] / den[-2]
    outside = np.flatnonzero(np.abs(y - final) > 0.02 * final)
    settling = t[outside[-1] + 1]
    overshoot = 100 * (y.max() - final) / final
    # Settling time and overshoot agree with the dense simulation.
    info = section(ctx, 'p1-stepinfo')['stepinfo']
    assert info['SettlingTime'] == pytest.approx(settling, abs=2e-5)
    assert info['Overshoot'] == pytest.approx(overshoot, rel=1e-4)


def test_page_answers_every_question(page):
    for key in ('p1-model', 'p1-poles', 'p1-shape', 'p1-stepinfo', 'p1-simulation', 'p1-energy', 'p1-bonus',
                'p2-closed-loop', 'p2-stability', 'p2-surfaces', 'p2-sse', 'p2-feasible', 'p2-simulation',
                'p2-signals', 'ladder', 'q5-chains'):
        assert f'<section id="{key}">' in page, key
    assert 'Not produced for these inputs' not in page
    # pole-zero map, velocity step, stability map, 2 surfaces, feasible map, rig and linear signals,
    # Q5 regions side by side and Q5 pole-zero maps, ladder overlays (as designed, remedy; transient
    # and, collapsed, the whole run)
    assert page.count('data:image/png;base64,') == 14
    assert page.count('<details><summary>the whole 6 s run') == 2
    # The seed finding and the chosen gains appear with their numbers.
    assert 'passive cart viscous friction B2 left out' in page
    assert 'Kp = 30 V/m, Kd = 2 V&middot;s/m' in page
    assert '<b>e<sub>ss</sub> = 0</b>' in page


def test_stability_count_matches_routh_hurwitz(ctx):
    # Count the stable points of the 11 x 11 grid with an independent criterion: the closed-loop
    # characteristic polynomial's roots via numpy, built here from the hand G1.
    num, den = hand_g1()
    tau = 0.005
    stable = 0
    for kp in np.linspace(-200, 200, 11):
        for kd in np.linspace(-10, 10, 11):
            char = np.polyadd(np.polymul([tau, 1.0], den), np.polymul([kp * tau + kd, kp], num))
            stable += bool(np.all(np.roots(char).real < 0))
    assert section(ctx, 'p2-stability')['stable_count'] == stable


def chain_g1(n):
    """Monic G1 of an n-cart chain (extra carts repeat the passive cart) by hand: the continuant
    of the tridiagonal impedance for det Z, the product of the couplings for the numerator."""
    r2 = (NG / RG) ** 2
    me, be, f, ke = M1 + JM * r2, B1 + BM * r2, NG * KT / RG, NG * KB / RG
    masses, fric = [me] + [M2] * (n - 1), [be] + [B2] * (n - 1)
    c = [BF, KF]
    diag = []
    for i in range(n):
        d = [masses[i], fric[i], 0.0]
        for _ in range((i > 0) + (i < n - 1)):
            d = np.polyadd(d, c)
        diag.append(np.asarray(d, float))

    def det_from(first):
        below, cur = np.array([1.0]), diag[n - 1]
        for i in range(n - 2, first - 1, -1):
            below, cur = cur, np.polysub(np.polymul(diag[i], cur), np.polymul(np.polymul(c, c), below))
        return cur
    num = f * np.array([1.0])
    for _ in range(n - 1):
        num = np.polymul(num, c)
    reduced = np.polyadd(np.polymul([LA, RA], det_from(0)[:-1]), ke * f * det_from(1))
    den = np.append(reduced, 0.0)
    return num / den[0], den / den[0]


def q5_section(page):
    start = page.index('<section id="q5-chains">')
    return page[start:page.index('</section>', start)]


def test_q5_section_holds_independent_counts_orders_and_crossover(ctx, page):
    cases = section(ctx, 'q5-chains')['cases']
    tau = 0.005
    counts = []
    for n in (2, 3, 4):
        num, den = chain_g1(n)
        stable = 0
        for kp in np.linspace(-200, 200, 21):
            for kd in np.linspace(-10, 10, 11):
                char = np.polyadd(np.polymul([tau, 1.0], den), np.polymul([kp * tau + kd, kp], num))
                stable += bool(np.all(np.roots(char).real < 0))
        counts.append(stable)
        # the P-only limit: 1/|G1| where the phase of G1(jw) is -180 degrees (dense log sweep)
        w = np.logspace(0, 2, 200001)
        g = np.polyval(num, 1j * w) / np.polyval(den, 1j * w)
        k = np.flatnonzero(np.diff(np.sign(g.imag)) != 0)
        k = k[g.real[k] < 0][0]
        assert f'{cases[n - 2]["p_gain_limit"]:.4g}' == f'{1 / abs(g[k]):.4g}', n
    assert [c['n_carts'] for c in cases] == [2, 3, 4]
    assert [c['stable_count'] for c in cases] == counts
    assert [c['order'] for c in cases] == [5, 7, 9]
    assert [c['numerator_degree'] for c in cases] == [1, 2, 3]
    assert [c['integrators'] for c in cases] == [1, 1, 1]
    assert [(f'{v:.7g}', k) for v, k in cases[-1]['zeros']] == [(f'{-KF / BF:.7g}', 3)]
    sec = q5_section(page)
    assert 'What stays the same' in sec and 'What changes' in sec


def test_bad_arguments_are_one_line_errors(tmp_path, capsys):
    assert cli.main(['report', '--out', str(tmp_path), '--kp', '30']) == 2
    assert 'flexcart: error: --kp and --kd go together' in capsys.readouterr().err
    assert cli.main(['report', '--out', str(tmp_path), '--params', str(tmp_path / 'none.yaml')]) == 2
    err = capsys.readouterr().err
    assert err.startswith('flexcart: error:') and 'does not exist' in err and err.count('\n') == 1
    assert cli.main(['report', '--out', str(tmp_path), '--chain-points', '1', '5']) == 2
    assert capsys.readouterr().err == 'flexcart: error: --chain-points needs at least 2 points per axis, got [1, 5]\n'
    assert cli.main(['report', '--out', str(tmp_path), '--chain-carts', '0', '2']) == 2
    assert capsys.readouterr().err.startswith('flexcart: error: --chain-carts must all be between 1 and 12, got [0, 2]')
    # A chain's transfer function loses its poles to round-off beyond 12 carts (as `flexcart model`
    # says): the page said a passive spring-damper chain of 40 carts had 16 unstable poles, exit 0.
    for bad in (['--carts', '13'], ['--chain-carts', '2', '40']):
        assert cli.main(['report', '--out', str(tmp_path), *bad]) == 2
        err = capsys.readouterr().err
        assert err.startswith('flexcart: error: --') and 'between 1 and 12' in err and err.count('\n') == 1, err
    # 25 M gain pairs: a MemoryError after 23 s, where --scan-points was refused at once.
    assert cli.main(['report', '--out', str(tmp_path), '--chain-points', '5000', '5000']) == 2
    assert capsys.readouterr().err == 'flexcart: error: grid of 25000000 points is larger than 20000000\n'
    assert cli.main(['report', '--out', str(tmp_path), '--plant', 'seed', '--carts', '3']) == 2
    err = capsys.readouterr().err
    assert err.startswith("flexcart: error: --plant seed is the seed's 2-cart G1") and err.count('\n') == 1


def test_q5_section_says_why_when_a_one_cart_file_cannot_be_extended():
    one_cart = load_params(n_carts=1)
    ctx = report.ReportContext(one_cart, kp=30.0, kd=2.0, chain_kp=(-200.0, 200.0, 5), chain_kd=(-10.0, 10.0, 3))
    html = report.build_html(ctx, [s for s in report.SECTIONS if s.key == 'q5-chains'])
    assert 'a 1-cart file has no coupling to repeat' in html and '<table' not in html
    assert ctx.cache['missing_sections'] == ['q5-chains']


# ---------------------------------------------------------------------------------------------
# The report as data: the sections' numbers, checked as numbers.

def hand_char_stable(num, den, kp_values, kd_values, tau=0.005):
    """Stable points of the PD loop on the grid by the eigenvalues of the companion matrices of
    the closed-loop characteristic polynomial (tau s + 1) Gd + ((Kp tau + Kd) s + Kp) Gn, built
    here (numpy), independent of the scan's Routh/residue code."""
    KP, KD = np.meshgrid(kp_values, kd_values, indexing='ij')
    base = np.polymul([tau, 1.0], den)
    n = base.size - 1
    char = np.tile(base, (KP.size, 1))
    char[:, -(num.size + 1):-1] += (KP.ravel() * tau + KD.ravel())[:, None] * num
    char[:, -num.size:] += KP.ravel()[:, None] * num
    monic = char[:, 1:] / char[:, :1]
    comp = np.zeros((KP.size, n, n))
    comp[:, 0, :] = -monic
    comp[:, np.arange(1, n), np.arange(n - 1)] = 1.0
    return (np.linalg.eigvals(comp).real.max(axis=1) < 0).reshape(KP.shape)


def scan_json(plant, tmp_path, capsys):
    assert cli.main(['scan', '--json', '--no-figures', '--plant', plant, '--out', str(tmp_path / plant)]) == 0
    import json
    return json.loads(capsys.readouterr().out)


@pytest.mark.parametrize('plant', ['derived', 'seed'])
def test_gain_plane_sections_equal_flexcart_scan_json(plant, tmp_path, capsys):
    from flexcart_core import model
    from flexcart_core.scan.grid import DEFAULT_KD, DEFAULT_KP
    ctx = report.ReportContext(load_params(), plant=plant)
    # The report's grid is the assignment's, the one `flexcart scan` uses by default.
    assert ctx.scan_kp == DEFAULT_KP == (-200.0, 200.0, 401)
    assert ctx.scan_kd == DEFAULT_KD == (-10.0, 10.0, 201)
    sections = {s.key: s for s in report.SECTIONS}
    stab = report.section_data(ctx, sections['p2-stability'])
    feas = report.section_data(ctx, sections['p2-feasible'])
    ref = scan_json(plant, tmp_path, capsys)
    assert stab['points'] == feas['points'] == ref['grid']['points'] == 401 * 201
    assert stab['stable_count'] == feas['stable_count'] == ref['stable_count']
    assert feas['feasible_count'] == ref['feasible_count']
    assert feas['feasible_kp_range'] == ref['feasible_kp_range']
    assert feas['feasible_kd_range'] == ref['feasible_kd_range']
    best = feas['best_feasible']
    assert (best['kp'], best['kd']) == (ref['best_feasible']['kp'], ref['best_feasible']['kd'])
    assert best['settling_time'] == pytest.approx(ref['best_feasible']['settling_time'], rel=1e-12)
    # The stable count against an independent criterion on the whole grid.
    num, den = hand_g1() if plant == 'derived' else (np.array(model.SEED_G1_NUM), np.array(model.SEED_G1_DEN))
    num, den = num / den[0], den / den[0]
    stable = hand_char_stable(num, den, np.linspace(-200, 200, 401), np.linspace(-10, 10, 201))
    assert stab['stable_count'] == int(stable.sum())
    # stable Kp/Kd extent of the independent map
    i, j = np.nonzero(stable)
    assert stab['stable_kp_range'] == {'min': -200 + float(i.min()), 'max': -200 + float(i.max())}
    assert stab['stable_kd_range']['min'] == pytest.approx(-10 + 0.1 * j.min(), abs=1e-9)
    if plant == 'derived':
        # The assignment-grid figures quoted in the issue (17,635 stable, 4,996 feasible, best (40, 1.8)).
        assert (stab['stable_count'], feas['feasible_count']) == (17635, 4996)
        assert (best['kp'], best['kd']) == pytest.approx((40.0, 1.8))


def test_model_section_carries_the_hand_coefficients_and_mathml():
    ctx = report.ReportContext(load_params(), kp=30.0, kd=2.0)
    sections = {s.key: s for s in report.SECTIONS}
    d = report.section_data(ctx, sections['p1-model'])
    num, den = hand_g1()
    np.testing.assert_allclose(d['g1'][0], num / den[0], rtol=1e-12)
    np.testing.assert_allclose(d['g1'][1], den / den[0], rtol=1e-12, atol=1e-300)
    html = report.TEMPLATES['p1-model'](d)
    assert html.count('<math xmlns="http://www.w3.org/1998/Math/MathML"') >= 4
    # the coefficients beside the formula: b1 = Bf F/den0 to 9 digits
    assert f'<td>{num[0] / den[0]:.9g}</td>' in html
    bonus = report.section_data(ctx, sections['p1-bonus'])
    values = {name: v for name, _, v in bonus['symbolic']['coefficients']}
    assert values['b0'] == pytest.approx(num[1] / den[0], rel=1e-12)
    assert values['a1'] == pytest.approx(den[4] / den[0], rel=1e-12)
    assert all(m.startswith('<m') for _, m, _ in bonus['symbolic']['coefficients'])


def test_closed_loop_section_numbers_are_the_hand_polynomials():
    ctx = report.ReportContext(load_params(), kp=30.0, kd=2.0)
    d = report.section_data(ctx, {s.key: s for s in report.SECTIONS}['p2-closed-loop'])
    num, den = hand_g1()
    tau = 0.005
    char = np.polyadd(np.polymul([tau, 1.0], den), np.polymul([30 * tau + 2.0, 30.0], num))
    np.testing.assert_allclose(d['den'] / d['den'][-1], char / char[-1], rtol=1e-9)
    assert sorted(p['pole'].real for p in d['poles']) == pytest.approx(sorted(np.roots(char).real), rel=1e-7)


def test_ladder_table_leaves_out_rungs_not_run_and_says_so_once(ctx, page):
    d = section(ctx, 'ladder')
    rungs = [r['rung'] for r in d['rows']]
    assert sorted(set(rungs)) == [1, 2, 3, 4] and len(rungs) == 16   # 2 variants x 2 steps x rungs 1-4
    assert all(r['status'] == 'ok' for r in d['rows'])
    assert [n for n, _ in d['not_run']] == [5, 6]
    start = page.index('<section id="ladder">')
    sec = page[start:page.index('</section>', start)]
    assert 'not run' not in sec.split('<table')[1]          # no row of a rung that did not run
    assert 'NaN</td><td>NaN' not in sec
    assert sec.count('are not run for this page') == 1


def test_ladder_text_gives_the_kick_of_the_pd_form_of_the_page():
    """A step r on the error meets the PD's high-frequency gain at once: Kp + Kd/tau for
    Kp + Kd s/(tau s + 1), but Kd/tau for (Kp + Kd s)/(tau s + 1) (its Kp term is filtered too).
    The page said (Kp + Kd/tau) r = 130 r for filtered-pd Kp 30, Kd 1, tau 0.01: it is 100 r."""
    pd = report.ReportContext(load_params(), kp=30.0, kd=1.0, tau=0.01, form='filtered-pd',
                              scan_kp=(-200.0, 200.0, 5), scan_kd=(-10.0, 10.0, 5),
                              chain_kp=(-200.0, 200.0, 5), chain_kd=(-10.0, 10.0, 5))
    d = section(pd, 'ladder')
    assert d['kick'] == pytest.approx(1.0 / 0.01)
    rung1 = [r for r in d['rows'] if r['rung'] == 1 and r['variant'] == 'as designed']
    for row in rung1:                        # the linear loop's first command is the kick itself
        assert row['peak_command'] == pytest.approx(100.0 * row['step'], rel=1e-6), row


def test_a_scan_grid_other_than_flexcart_scan_s_names_its_command(page):
    # The page called an 11 x 11 grid "the grid of flexcart scan" (401 x 201).
    assert '<code>flexcart scan --kp -200 200 11 --kd -10 10 11</code>' in page
    assert 'the grid of <code>flexcart scan</code>' not in page
