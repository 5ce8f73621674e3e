"""Formulas of the report as presentation MathML (sympy's printer): browsers render it natively,
offline, with no script."""
from __future__ import annotations

import sympy as sp
from sympy.printing.mathml import mathml

s = sp.Symbol('s')


def block(*parts: str) -> str:
    """A displayed formula from MathML fragments (each a sympy-printed expression or literal MathML)."""
    return f'<math xmlns="http://www.w3.org/1998/Math/MathML" display="block"><mrow>{"".join(parts)}</mrow></math>'


def inline(*parts: str) -> str:
    return f'<math xmlns="http://www.w3.org/1998/Math/MathML"><mrow>{"".join(parts)}</mrow></math>'


def ml(expr, dot: bool = False) -> str:
    """A sympy expression as presentation MathML (dot: a centred dot between factors, for the
    products of multi-letter parameter names)."""
    return mathml(expr, printer='presentation', mul_symbol='dot' if dot else None)


def lhs(name: str, sub: str, arg: str = 's') -> str:
    """`G_1(s) =` as MathML."""
    return (f'<msub><mi>{name}</mi><mn>{sub}</mn></msub><mo>(</mo><mi>{arg}</mi><mo>)</mo><mo>=</mo>'
            if sub else f'<mi>{name}</mi><mo>(</mo><mi>{arg}</mi><mo>)</mo><mo>=</mo>')


def op(text: str) -> str:
    return f'<mo>{text}</mo>'


def terms(pairs, dot: bool = False) -> str:
    """sum of coefficient * s^k in the given order (highest power first), as MathML; pairs:
    (sympy coefficient, power). Negative numbers are written as a minus sign."""
    out = []
    for coef, k in pairs:
        negative = coef.is_number and bool(coef < 0)
        term = (-coef if negative else coef) * s ** k if coef != 1 or k == 0 else s ** k
        out.append(('<mo>&minus;</mo>' if negative else ('<mo>+</mo>' if out else '')) + ml(term, dot))
    return '<mrow>' + ''.join(out) + '</mrow>'


def poly(coeffs, digits: int = 6) -> str:
    """sum c_k s^k (highest power first), the coefficients rounded to `digits` significant digits."""
    c = [float(x) for x in coeffs]
    n = len(c) - 1
    return terms([(_number(x, digits), n - i) for i, x in enumerate(c) if x != 0.0])


def _number(x: float, digits: int):
    """x rounded to `digits` significant digits; whole numbers below 10^digits without '.0'."""
    v = float(f'{x:.{digits}g}')
    return sp.Integer(int(v)) if v == int(v) and abs(v) < 10 ** digits else sp.Float(v, digits)


def fraction(num, den) -> str:
    """num/den as one MathML fraction (no cancellation)."""
    return f'<mfrac><mrow>{num}</mrow><mrow>{den}</mrow></mfrac>'


def tf(num, den, digits: int = 6) -> str:
    """A transfer function with numeric coefficients as a MathML fraction."""
    return fraction(poly(num, digits), poly(den, digits))


def coefficient_names(num, den, num_letter: str = 'b', den_letter: str = 'a') -> tuple[list, list]:
    """Names b_k, a_k (k = power of s) of the non-zero coefficients of num/den with a monic den."""
    nb, na = len(num) - 1, len(den) - 1
    bn = [f'{num_letter}{nb - i}' if float(c) != 0 else None for i, c in enumerate(num)]
    an = [None if float(c) == 0 or (i == 0 and float(c) == 1.0) else f'{den_letter}{na - i}'
          for i, c in enumerate(den)]
    return bn, an


def general_tf(num, den, num_letter: str = 'b', den_letter: str = 'a', names=None) -> str:
    """num/den in named coefficients: (b1 s + b0)/(s^5 + a4 s^4 + ... + a1 s), for a monic den;
    names: (bn, an) to use instead (G2 keeps the names of G1's coefficients)."""
    bn, an = names or coefficient_names(num, den, num_letter, den_letter)
    nb, na = len(num) - 1, len(den) - 1
    top = [(sp.Symbol(f'{name[0]}_{name[1:]}'), nb - i) for i, name in enumerate(bn) if name]
    bottom = ([] if an[0] else [(sp.Integer(1), na)]) + [(sp.Symbol(f'{name[0]}_{name[1:]}'), na - i)
                                                         for i, name in enumerate(an) if name]
    return fraction(terms(top), terms(bottom))


def symbolic_g1(n_carts: int) -> dict:
    """G1 of the sympy derivation (flexcart_core.symbolic) as MathML: the factored numerator over
    the denominator collected in s, and each monic coefficient (b_k, a_k) as its own formula."""
    from flexcart_core import symbolic
    d = symbolic.derive(n_carts)
    num_expr = sp.factor(sum(c * s ** (len(d.num) - 1 - i) for i, c in enumerate(d.num)))
    den = terms([(sp.factor(c), len(d.den) - 1 - i) for i, c in enumerate(d.den) if c != 0], dot=True)
    nb, na = len(d.num_monic) - 1, len(d.den_monic) - 1
    coeffs = [(f'b{nb - i}', ml(c, dot=True)) for i, c in enumerate(d.num_monic)]
    coeffs += [(f'a{na - i}', ml(c, dot=True)) for i, c in enumerate(d.den_monic) if i > 0 and c != 0]
    return {'g1': fraction(ml(num_expr, dot=True), den), 'coefficients': coeffs}


def symbol(name: str) -> str:
    """b1 -> <msub><mi>b</mi><mn>1</mn></msub>."""
    return ml(sp.Symbol(f'{name[0]}_{name[1:]}')) if len(name) > 1 else ml(sp.Symbol(name))

