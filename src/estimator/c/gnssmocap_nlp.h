/* gnssmocap exported NLP: objective, gradient, constraints, Jacobian and Hessian of the
 * Lagrangian of one MAP problem (eq. 2.21), assembled over the horizon from the generated
 * per-stage functions in gnssmocap_stages.c.
 *
 *   min_x f(x, p)   s.t.  lbg <= g(x, p) <= ubg
 *
 * x: decision vector (manifest.json "variables"), p: parameter vector (manifest.json
 * "parameters"; measurements, sigmas, presence flags), both double arrays.
 * The index tables of the problem (which variables and parameters every stage instance reads)
 * are in problem.bin, written by `gnssmocap export-solver`.
 *
 * All functions return 0 on success, nonzero on error (see gm_last_error()).
 */
#ifndef GNSSMOCAP_NLP_H
#define GNSSMOCAP_NLP_H

#ifdef __cplusplus
extern "C" {
#endif

typedef struct gm_nlp gm_nlp;

/* Read problem.bin; NULL on failure (gm_last_error() says why). */
gm_nlp *gm_nlp_load(const char *path);
void gm_nlp_free(gm_nlp *nlp);
const char *gm_last_error(void);

long long gm_n_x(const gm_nlp *nlp);
long long gm_n_p(const gm_nlp *nlp);
long long gm_n_g(const gm_nlp *nlp);
/* constraint bounds (n_g each) */
const double *gm_lbg(const gm_nlp *nlp);
const double *gm_ubg(const gm_nlp *nlp);

/* f(x, p) */
int gm_objective(const gm_nlp *nlp, const double *x, const double *p, double *f);
/* f and its gradient (dense, n_x) */
int gm_gradient(const gm_nlp *nlp, const double *x, const double *p, double *f, double *grad);
/* g(x, p) (n_g) */
int gm_constraints(const gm_nlp *nlp, const double *x, const double *p, double *g);
/* Jacobian of g as triplets (row, col, value); gm_jacobian_nnz() entries, no duplicates */
long long gm_jacobian_nnz(const gm_nlp *nlp);
int gm_jacobian(const gm_nlp *nlp, const double *x, const double *p, long long *rows, long long *cols, double *vals);
/* upper triangle of lam_f * hess f + sum_i lam_g[i] hess g_i as triplets (row <= col);
 * gm_hessian_nnz() entries, duplicates must be summed by the caller */
long long gm_hessian_nnz(const gm_nlp *nlp);
int gm_hessian(const gm_nlp *nlp, const double *x, const double *p, double lam_f, const double *lam_g,
               long long *rows, long long *cols, double *vals);

#ifdef __cplusplus
}
#endif
#endif
