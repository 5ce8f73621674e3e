"""Formulas of the report as presentation MathML (sympy's printer): browsers render it natively,
offline, with no script."""
from __future__ import annotations

import numpy as np
import sympy as sp
from sympy.printing.mathml import mathml

s = sp.Symbol('s')


def block(*parts: str) -> str:
    """A displayed formula from MathML fragments (each a sympy-printed expression or literal MathML)."""
    return f'<math xmlns="http://www.w3.org/1998/Math/MathML" display="block"><mrow>{"".join(parts)}</mrow></math>'


def inline(*parts: str) -> str:
    return f'<math xmlns="http://www.w3.org/1998/Math/MathML"><mrow>{"".join(parts)}</mrow></math>'


def ml(expr) -> str:
    """A sympy expression as presentation MathML."""
    return mathml(expr, printer='presentation')


def lhs(name: str, sub: str, arg: str = 's') -> str:
    """`G_1(s) =` as MathML."""
    return (f'<msub><mi>{name}</mi><mn>{sub}</mn></msub><mo>(</mo><mi>{arg}</mi><mo>)</mo><mo>=</mo>'
            if sub else f'<mi>{name}</mi><mo>(</mo><mi>{arg}</mi><mo>)</mo><mo>=</mo>')


def op(text: str) -> str:
    return f'<mo>{text}</mo>'


def poly(coeffs, digits: int = 6):
    """sum c_k s^k (highest power first) with the coefficients rounded to `digits` significant digits."""
    c = [float(x) for x in coeffs]
    n = len(c) - 1
    return sp.Add(*[sp.Float(x, digits) * s ** (n - i) if x != 1.0 else s ** (n - i)
                    for i, x in enumerate(c) if x != 0.0], evaluate=True)


def fraction(num, den) -> str:
    """num/den as one MathML fraction (no cancellation)."""
    return f'<mfrac><mrow>{num}</mrow><mrow>{den}</mrow></mfrac>'


def tf(num, den, digits: int = 6) -> str:
    """A transfer function with numeric coefficients as a MathML fraction."""
    return fraction(ml(poly(num, digits)), ml(poly(den, digits)))


def coefficient_names(num, den, num_letter: str = 'b', den_letter: str = 'a') -> tuple[list, list]:
    """Names b_k, a_k (k = power of s) of the non-zero coefficients of num/den with a monic den."""
    nb, na = len(num) - 1, len(den) - 1
    bn = [f'{num_letter}{nb - i}' if float(c) != 0 else None for i, c in enumerate(num)]
    an = [None if float(c) == 0 or (i == 0 and float(c) == 1.0) else f'{den_letter}{na - i}'
          for i, c in enumerate(den)]
    return bn, an


def general_tf(num, den, num_letter: str = 'b', den_letter: str = 'a') -> str:
    """num/den in named coefficients: (b1 s + b0)/(s^5 + a4 s^4 + ... + a1 s), for a monic den."""
    bn, an = coefficient_names(num, den, num_letter, den_letter)
    nb, na = len(num) - 1, len(den) - 1
    top = sp.Add(*[sp.Symbol(f'{name[0]}_{name[1:]}') * s ** (nb - i) for i, name in enumerate(bn) if name])
    bottom = sp.Add(*([] if an[0] else [s ** na]), *[sp.Symbol(f'{name[0]}_{name[1:]}') * s ** (na - i)
                                                     for i, name in enumerate(an) if name])
    return fraction(ml(top), ml(bottom))


def symbolic_g1(n_carts: int) -> dict:
    """G1 of the sympy derivation (flexcart_plant.symbolic) as MathML: the factored numerator over
    the denominator collected in s, and each monic coefficient (b_k, a_k) as its own formula."""
    from flexcart_plant import symbolic
    d = symbolic.derive(n_carts)
    num_expr = sp.factor(sum(c * s ** (len(d.num) - 1 - i) for i, c in enumerate(d.num)))
    den_expr = sp.collect(sp.expand(sum(c * s ** (len(d.den) - 1 - i) for i, c in enumerate(d.den))), s)
    nb, na = len(d.num_monic) - 1, len(d.den_monic) - 1
    coeffs = [(f'b{nb - i}', ml(c)) for i, c in enumerate(d.num_monic)]
    coeffs += [(f'a{na - i}', ml(c)) for i, c in enumerate(d.den_monic) if i > 0 and c != 0]
    return {'g1': fraction(ml(num_expr), ml(den_expr)), 'coefficients': coeffs}


def symbol(name: str) -> str:
    """b1 -> <msub><mi>b</mi><mn>1</mn></msub>."""
    return ml(sp.Symbol(f'{name[0]}_{name[1:]}')) if len(name) > 1 else ml(sp.Symbol(name))


def numeric_poly_values(coeffs) -> list[float]:
    return [float(c) for c in np.asarray(coeffs, float)]
