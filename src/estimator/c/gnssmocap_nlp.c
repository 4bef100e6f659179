/* gnssmocap exported NLP: assembly of the per-stage generated functions over the horizon.
 * See gnssmocap_nlp.h for the API and README.md of the exported directory for the formats.
 * Plain C99, no dependencies beyond libm and the generated gnssmocap_stages.c. */
#include "gnssmocap_nlp.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "gnssmocap_dispatch.h"

struct gm_stage {
    const gm_stage_code *code;
    long long kind, n_inst, n_z, n_th, n_out, n_jnz, n_hnz;
    long long *var_idx, *par_idx, *jac_rows, *jac_cols, *hess_i, *hess_j;
    double *lbg, *ubg;
    long long g_off; /* first constraint row (constraint stages) */
};

struct gm_nlp {
    long long n_x, n_p, n_g, n_stages, jac_nnz, hess_nnz;
    struct gm_stage *stages;
    double *lbg, *ubg;
    /* scratch: largest stage's z, theta, outputs and CasADi work vectors */
    double *z, *th, *out0, *out1, *w;
    long long *iw;
    const double **arg;
    double **res;
};

static char gm_err[256];
const char *gm_last_error(void) { return gm_err; }

static int rd(FILE *fh, void *buf, size_t size, size_t n) { return fread(buf, size, n, fh) == n ? 0 : -1; }

static long long *rd_idx(FILE *fh, long long n) {
    long long *a = (long long *)malloc(sizeof(long long) * (size_t)(n > 0 ? n : 1));
    if (a && n > 0 && rd(fh, a, sizeof(long long), (size_t)n)) { free(a); return NULL; }
    return a;
}

void gm_nlp_free(gm_nlp *nlp) {
    long long i;
    if (!nlp) return;
    for (i = 0; i < nlp->n_stages; ++i) {
        struct gm_stage *s = &nlp->stages[i];
        free(s->var_idx); free(s->par_idx); free(s->jac_rows); free(s->jac_cols);
        free(s->hess_i); free(s->hess_j); free(s->lbg); free(s->ubg);
    }
    free(nlp->stages); free(nlp->lbg); free(nlp->ubg);
    free(nlp->z); free(nlp->th); free(nlp->out0); free(nlp->out1); free(nlp->w);
    free(nlp->iw); free(nlp->arg); free(nlp->res);
    free(nlp);
}

#define MAXL(a, b) ((a) > (b) ? (a) : (b))

gm_nlp *gm_nlp_load(const char *path) {
    FILE *fh = fopen(path, "rb");
    char magic[8];
    long long i, hdr[3], sz_arg = 0, sz_res = 0, sz_iw = 0, sz_w = 0, max_z = 1, max_th = 1, max_out = 1;
    gm_nlp *nlp;
    if (!fh) { snprintf(gm_err, sizeof gm_err, "%s: cannot open", path); return NULL; }
    if (rd(fh, magic, 1, 8) || memcmp(magic, "GMNLP001", 8) || rd(fh, hdr, sizeof(long long), 3)) {
        snprintf(gm_err, sizeof gm_err, "%s: not a gnssmocap problem file (GMNLP001)", path);
        fclose(fh);
        return NULL;
    }
    nlp = (gm_nlp *)calloc(1, sizeof(gm_nlp));
    nlp->n_x = hdr[0]; nlp->n_p = hdr[1]; nlp->n_stages = hdr[2];
    nlp->stages = (struct gm_stage *)calloc((size_t)MAXL(nlp->n_stages, 1), sizeof(struct gm_stage));
    for (i = 0; i < nlp->n_stages; ++i) {
        struct gm_stage *s = &nlp->stages[i];
        long long h[8];
        if (rd(fh, h, sizeof(long long), 8) || h[0] < 0 || h[0] >= gm_n_stage_codes) goto bad;
        s->code = &gm_stage_codes[h[0]];
        s->kind = h[1]; s->n_inst = h[2]; s->n_z = h[3]; s->n_th = h[4]; s->n_out = h[5]; s->n_jnz = h[6]; s->n_hnz = h[7];
        if (s->kind != s->code->kind) goto bad;
        if (!(s->var_idx = rd_idx(fh, s->n_inst * s->n_z)) || !(s->par_idx = rd_idx(fh, s->n_inst * s->n_th)) ||
            !(s->jac_rows = rd_idx(fh, s->n_jnz)) || !(s->jac_cols = rd_idx(fh, s->n_jnz)) ||
            !(s->hess_i = rd_idx(fh, s->n_hnz)) || !(s->hess_j = rd_idx(fh, s->n_hnz)))
            goto bad;
        if (s->kind == GM_CONSTRAINT) {
            s->lbg = (double *)malloc(sizeof(double) * (size_t)s->n_out);
            s->ubg = (double *)malloc(sizeof(double) * (size_t)s->n_out);
            if (rd(fh, s->lbg, sizeof(double), (size_t)s->n_out) || rd(fh, s->ubg, sizeof(double), (size_t)s->n_out)) goto bad;
            s->g_off = nlp->n_g;
            nlp->n_g += s->n_inst * s->n_out;
            nlp->jac_nnz += s->n_inst * s->n_jnz;
        }
        nlp->hess_nnz += s->n_inst * s->n_hnz;
        max_z = MAXL(max_z, s->n_z); max_th = MAXL(max_th, s->n_th); max_out = MAXL(max_out, MAXL(s->n_out, MAXL(s->n_jnz, s->n_hnz)));
        max_out = MAXL(max_out, s->n_z);
        if (s->code->fval) {
            const gm_work works[3] = {s->code->fval_work, s->code->fgrad_work, s->code->fhess_work};
            int k;
            for (k = 0; k < 3; ++k) {
                long long a, r, iw, w;
                works[k](&a, &r, &iw, &w);
                sz_arg = MAXL(sz_arg, a); sz_res = MAXL(sz_res, r); sz_iw = MAXL(sz_iw, iw); sz_w = MAXL(sz_w, w);
            }
        }
    }
    fclose(fh);
    nlp->lbg = (double *)malloc(sizeof(double) * (size_t)MAXL(nlp->n_g, 1));
    nlp->ubg = (double *)malloc(sizeof(double) * (size_t)MAXL(nlp->n_g, 1));
    for (i = 0; i < nlp->n_stages; ++i) {
        struct gm_stage *s = &nlp->stages[i];
        long long k, e;
        if (s->kind != GM_CONSTRAINT) continue;
        for (k = 0; k < s->n_inst; ++k)
            for (e = 0; e < s->n_out; ++e) {
                nlp->lbg[s->g_off + k * s->n_out + e] = s->lbg[e];
                nlp->ubg[s->g_off + k * s->n_out + e] = s->ubg[e];
            }
    }
    nlp->z = (double *)malloc(sizeof(double) * (size_t)max_z);
    nlp->th = (double *)malloc(sizeof(double) * (size_t)max_th);
    nlp->out0 = (double *)malloc(sizeof(double) * (size_t)max_out);
    nlp->out1 = (double *)malloc(sizeof(double) * (size_t)max_out);
    nlp->w = (double *)malloc(sizeof(double) * (size_t)MAXL(sz_w, 1));
    nlp->iw = (long long *)malloc(sizeof(long long) * (size_t)MAXL(sz_iw, 1));
    nlp->arg = (const double **)malloc(sizeof(double *) * (size_t)MAXL(sz_arg, 3));
    nlp->res = (double **)malloc(sizeof(double *) * (size_t)MAXL(sz_res, 2));
    return nlp;
bad:
    snprintf(gm_err, sizeof gm_err, "%s: truncated or inconsistent stage table (stage %lld)", path, i);
    fclose(fh);
    gm_nlp_free(nlp);
    return NULL;
}

long long gm_n_x(const gm_nlp *nlp) { return nlp->n_x; }
long long gm_n_p(const gm_nlp *nlp) { return nlp->n_p; }
long long gm_n_g(const gm_nlp *nlp) { return nlp->n_g; }
const double *gm_lbg(const gm_nlp *nlp) { return nlp->lbg; }
const double *gm_ubg(const gm_nlp *nlp) { return nlp->ubg; }
long long gm_jacobian_nnz(const gm_nlp *nlp) { return nlp->jac_nnz; }
long long gm_hessian_nnz(const gm_nlp *nlp) { return nlp->hess_nnz; }

/* gather instance k's z and theta into the scratch vectors */
static void gather(const gm_nlp *nlp, const struct gm_stage *s, long long k, const double *x, const double *p) {
    long long j;
    for (j = 0; j < s->n_z; ++j) nlp->z[j] = x[s->var_idx[k * s->n_z + j]];
    for (j = 0; j < s->n_th; ++j) nlp->th[j] = p[s->par_idx[k * s->n_th + j]];
}

static int call(const gm_nlp *nlp, gm_fun f, const double *a0, const double *a1, const double *a2, double *r0, double *r1) {
    nlp->arg[0] = a0; nlp->arg[1] = a1; nlp->arg[2] = a2;
    nlp->res[0] = r0; nlp->res[1] = r1;
    return f(nlp->arg, nlp->res, nlp->iw, nlp->w, 0);
}

/* the filter's arrival prior: f = 1/2 d^T H d + g^T d, d = z - z_bar, theta = [z_bar, g, H col-major] */
static double quad(const gm_nlp *nlp, const struct gm_stage *s, double *grad_local) {
    long long n = s->n_z, i, j;
    const double *zb = nlp->th, *g = nlp->th + n, *H = nlp->th + 2 * n;
    double f = 0.0;
    for (i = 0; i < n; ++i) {
        double hd = 0.0, di = nlp->z[i] - zb[i];
        for (j = 0; j < n; ++j) hd += H[j * n + i] * (nlp->z[j] - zb[j]);
        f += 0.5 * di * hd + g[i] * di;
        if (grad_local) grad_local[i] = hd + g[i];
    }
    return f;
}

int gm_objective(const gm_nlp *nlp, const double *x, const double *p, double *f) {
    long long i, k;
    *f = 0.0;
    for (i = 0; i < nlp->n_stages; ++i) {
        const struct gm_stage *s = &nlp->stages[i];
        if (s->kind == GM_CONSTRAINT) continue;
        for (k = 0; k < s->n_inst; ++k) {
            gather(nlp, s, k, x, p);
            if (s->kind == GM_QUADRATIC) { *f += quad(nlp, s, NULL); continue; }
            if (call(nlp, s->code->fval, nlp->z, nlp->th, NULL, nlp->out0, NULL)) return 1;
            *f += nlp->out0[0];
        }
    }
    return 0;
}

int gm_gradient(const gm_nlp *nlp, const double *x, const double *p, double *f, double *grad) {
    long long i, k, j;
    *f = 0.0;
    memset(grad, 0, sizeof(double) * (size_t)nlp->n_x);
    for (i = 0; i < nlp->n_stages; ++i) {
        const struct gm_stage *s = &nlp->stages[i];
        if (s->kind == GM_CONSTRAINT) continue;
        for (k = 0; k < s->n_inst; ++k) {
            double fk;
            gather(nlp, s, k, x, p);
            if (s->kind == GM_QUADRATIC) {
                fk = quad(nlp, s, nlp->out1);
            } else {
                if (call(nlp, s->code->fgrad, nlp->z, nlp->th, NULL, nlp->out0, nlp->out1)) return 1;
                fk = nlp->out0[0];
            }
            *f += fk;
            for (j = 0; j < s->n_z; ++j) grad[s->var_idx[k * s->n_z + j]] += nlp->out1[j];
        }
    }
    return 0;
}

int gm_constraints(const gm_nlp *nlp, const double *x, const double *p, double *g) {
    long long i, k;
    for (i = 0; i < nlp->n_stages; ++i) {
        const struct gm_stage *s = &nlp->stages[i];
        if (s->kind != GM_CONSTRAINT) continue;
        for (k = 0; k < s->n_inst; ++k) {
            gather(nlp, s, k, x, p);
            if (call(nlp, s->code->fval, nlp->z, nlp->th, NULL, g + s->g_off + k * s->n_out, NULL)) return 1;
        }
    }
    return 0;
}

int gm_jacobian(const gm_nlp *nlp, const double *x, const double *p, long long *rows, long long *cols, double *vals) {
    long long i, k, e, n = 0;
    for (i = 0; i < nlp->n_stages; ++i) {
        const struct gm_stage *s = &nlp->stages[i];
        if (s->kind != GM_CONSTRAINT) continue;
        for (k = 0; k < s->n_inst; ++k) {
            gather(nlp, s, k, x, p);
            if (call(nlp, s->code->fgrad, nlp->z, nlp->th, NULL, nlp->out0, nlp->out1)) return 1;
            for (e = 0; e < s->n_jnz; ++e, ++n) {
                rows[n] = s->g_off + k * s->n_out + s->jac_rows[e];
                cols[n] = s->var_idx[k * s->n_z + s->jac_cols[e]];
                vals[n] = nlp->out1[e];
            }
        }
    }
    return 0;
}

int gm_hessian(const gm_nlp *nlp, const double *x, const double *p, double lam_f, const double *lam_g,
               long long *rows, long long *cols, double *vals) {
    long long i, k, e, n = 0;
    for (i = 0; i < nlp->n_stages; ++i) {
        const struct gm_stage *s = &nlp->stages[i];
        for (k = 0; k < s->n_inst; ++k) {
            gather(nlp, s, k, x, p);
            if (s->kind == GM_QUADRATIC) {
                for (e = 0; e < s->n_hnz; ++e) nlp->out0[e] = lam_f * nlp->th[2 * s->n_z + s->hess_j[e] * s->n_z + s->hess_i[e]];
            } else if (s->kind == GM_CONSTRAINT) {
                if (call(nlp, s->code->fhess, nlp->z, nlp->th, lam_g + s->g_off + k * s->n_out, nlp->out0, NULL)) return 1;
            } else {
                if (call(nlp, s->code->fhess, nlp->z, nlp->th, &lam_f, nlp->out0, NULL)) return 1;
            }
            for (e = 0; e < s->n_hnz; ++e, ++n) {
                long long a = s->var_idx[k * s->n_z + s->hess_i[e]], b = s->var_idx[k * s->n_z + s->hess_j[e]];
                rows[n] = a < b ? a : b;
                cols[n] = a < b ? b : a;
                vals[n] = nlp->out0[e];
            }
        }
    }
    return 0;
}
